//! The real-time stack with real processes (DESIGN.md §2, §3, §6): `finstack run` against
//! `finstack sim`, the recording, the histograms, the shared memory left behind, and shutdown
//! by signal. Each test uses its own iceoryx2 prefix and run directory; the tests of this
//! file run one at a time (they pin real-time processes to the same cores).
//!
//! No timing is asserted: latency figures depend on the host and are reported by
//! `finstack bench`, not judged here.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use finstack::rt::latency::parse_hgrm;
use finstack::wire::samples::valve_flags;
use finstack::RunSummary;

use crate::common::*;

/// Messages per topic in an MCAP file, and the last valve sample.
fn mcap_contents(path: &Path) -> (BTreeMap<String, u64>, Option<serde_json::Value>) {
    let messages = mcap_messages(path);
    let mut counts = BTreeMap::new();
    for (t, _) in &messages {
        *counts.entry(t.clone()).or_insert(0) += 1;
    }
    (counts, topic(&messages, "valve").last().cloned())
}

fn section<T: Clone>(s: &Option<T>, key: &str) -> T {
    s.clone().unwrap_or_else(|| panic!("summary has {key}"))
}

/// The whole contract of one lockstep run.
fn check_lockstep_run(cfg: &Path, tag: &str) {
    let cfg_name = cfg.display().to_string();
    let dir = tempfile::tempdir().unwrap();
    let (run_dir, sim_dir) = (dir.path().join("run"), dir.path().join("sim"));
    let pfx = prefix(tag);
    let cfg_s = cfg.to_str().unwrap();
    run_ok(&mut finstack(&[
        "run",
        "--quiet",
        "--config",
        cfg_s,
        "--ipc-prefix",
        &pfx,
        "--out",
        run_dir.to_str().unwrap(),
    ]));
    run_ok(&mut finstack(&["sim", "--config", cfg_s, "--out", sim_dir.to_str().unwrap()]));

    // Determinism: byte-for-byte the same trajectory.
    let run_traj = std::fs::read(run_dir.join("trajectory.csv")).unwrap();
    let sim_traj = std::fs::read(sim_dir.join("trajectory.csv")).unwrap();
    if run_traj != sim_traj {
        let (r, s) = (String::from_utf8_lossy(&run_traj), String::from_utf8_lossy(&sim_traj));
        let first = r.lines().zip(s.lines()).find(|(a, b)| a != b);
        let counters = std::fs::read_to_string(run_dir.join("controller.json")).unwrap_or_default();
        let counters = counters.split("\"counters\"").nth(1).unwrap_or("").chars().take(600).collect::<String>();
        panic!("{cfg_name}: run and sim trajectories differ; first difference (run, sim): {first:?}; controller counters: {counters}");
    }

    let summary = RunSummary::read(&run_dir.join("summary.json")).unwrap();
    let cycles = summary.cycles;
    let faults = section(&summary.faults, "faults");
    assert_eq!(faults.stale_states, 0, "{faults:?}");
    assert_eq!(faults.held_cycles, 0, "{faults:?}");
    assert!(faults.lost_samples.values().all(|&n| n == 0), "{faults:?}");
    let deadline = section(&summary.deadline, "deadline");
    assert_eq!(deadline.miss_events.len() as u64, deadline.response_misses, "every miss is named by cycle");
    assert_eq!(deadline.actuation_miss_events.len() as u64, deadline.actuation_misses);

    // Every histogram holds one value per cycle, in summary.json and in its .hgrm file.
    let latency = section(&summary.latency_ns, "latency_ns");
    for measure in ["wake", "compute", "response", "state_age", "actuation"] {
        assert_eq!(latency[measure].count, cycles, "{measure} count");
        let hgrm = parse_hgrm(&std::fs::read_to_string(run_dir.join(format!("{measure}.hgrm"))).unwrap()).unwrap();
        assert_eq!(hgrm.total_count, cycles, "{measure}.hgrm total");
        assert_eq!(hgrm.rows.last().unwrap().total_count, cycles, "{measure}.hgrm last row");
        assert!((hgrm.max_us - latency[measure].max as f64 / 1000.0).abs() <= 0.001 * hgrm.max_us + 0.001);
    }

    // The recording holds every sample every producer sent.
    let controller = json(&run_dir.join("controller.json"));
    let valve = json(&run_dir.join("valve.json"));
    let plant = json(&run_dir.join("plant-1.json"));
    // What the valve driver published: one sample per applied command, one per watchdog
    // vent, and the one shutdown vent of a driver that stopped vented (one driver, one stop).
    assert_eq!(valve["vented_on_exit"], serde_json::Value::Bool(true));
    let sent_valve = valve["counters"]["applied"].as_u64().unwrap()
        + valve["counters"]["watchdog_vent_samples"].as_u64().unwrap()
        + u64::from(valve["vented_on_exit"] == serde_json::Value::Bool(true));
    let (counts, last_valve) = mcap_contents(&run_dir.join("recording.mcap"));
    assert_eq!(controller["counters"]["cycles"].as_u64(), Some(cycles));
    assert_eq!(counts["telemetry"], cycles);
    // one command per cycle, plus the hold command of each lockstep stall
    let stalls = controller["counters"]["lockstep_stalls"].as_u64().unwrap();
    assert_eq!(counts["command"], cycles + stalls);
    assert_eq!(counts["state"], plant["counters"]["states"].as_u64().unwrap());
    assert_eq!(counts["state"], cycles + 1, "lockstep: k = 0 plus one per command");
    assert_eq!(counts["valve"], sent_valve);
    let logger = json(&run_dir.join("logger.json"));
    for (topic, n) in &counts {
        assert_eq!(faults.recorded_samples[topic], *n, "logger's own count for {topic}");
        assert!(logger["topics"][topic].is_array());
    }
    let last_valve = last_valve.unwrap();
    assert_ne!(last_valve["flags"].as_u64().unwrap() & u64::from(valve_flags::SHUTDOWN_VENTED), 0);

    // The loop made no system-allocator call; the platform section says what was obtained.
    let platform = section(&summary.platform, "platform");
    assert_eq!(platform.loop_allocations.expect("RtAllocator installed").rt_system_allocations, 0);
    for p in ["fin-controller", "fin-valve", "fin-plant", "fin-logger"] {
        assert!(platform.processes.contains_key(p), "{p} missing from platform");
    }
    // Every real-time loop ran under the RT allocator and made no call of its own: the
    // controller, valve driver, plant emulator and a sentinel per core the stack uses.
    let mut rt_loops: Vec<String> = ["fin-controller", "fin-valve", "fin-plant"].map(String::from).to_vec();
    let stack_cores = finstack::Config::load(Some(cfg)).unwrap().rt.stack_cores();
    rt_loops.extend(stack_cores.iter().map(|c| format!("fin-sentinel-{c}")));
    for name in &rt_loops {
        let a =
            platform.rt_loops.get(name).unwrap_or_else(|| panic!("{name}'s loop allocations: {:?}", platform.rt_loops));
        assert!(a.own().is_zero(), "{name}'s loop called the system allocator itself: {a:?}");
    }
    assert!(
        finstack::view::summary_text::run_table(&summary).contains("RT loop allocations/frees: controller 0/0"),
        "the run table prints them"
    );
    assert!(!platform.host.kernel_release.is_empty());

    // Nothing of this stack is left in shared memory.
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn lockstep_run_reproduces_sim_and_records_everything_paper_sine() {
    let _g = serial();
    check_lockstep_run(&config("paper-sine.toml"), "s");
}

#[test]
fn lockstep_run_reproduces_sim_and_records_everything_paper_step() {
    let _g = serial();
    check_lockstep_run(&config("paper-step.toml"), "p");
}

#[test]
fn lockstep_run_at_1_khz_loses_nothing() {
    // 1 kHz for 3 s: the logger must keep up with 4 topics at 1000 samples/s each. The
    // default hold and watchdog timeouts (3 periods) are 3 ms here, shorter than the host's
    // vCPU stalls on this VM (10–120 ms), which would then hold the fin or vent the valves —
    // tested elsewhere; here lockstep rides over a stall of up to 250 ms, as it is meant to.
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("khz.toml");
    let toml = "name = \"khz\"\n[loop]\nperiod_s = 0.001\nduration_s = 3.0\n\
                [controller]\nstale_after_periods = 250\n[valve]\nwatchdog_periods = 250\n";
    std::fs::write(&cfg, toml).unwrap();
    check_lockstep_run(&cfg, "k");
}

/// DESIGN.md §4's dead time (`[plant] delay_s`), with the lag and the noise of a lab's fin and
/// the identification chirp: the lockstep emulator holds its measurement back exactly as
/// `finstack sim`'s plant does (byte-equal trajectories), and the recording replays with
/// Δu = 0 on every cycle. The delay (25 ms, 3 periods by the ⌈delay/h⌉ rule) is not a whole
/// number of periods, so the rounding is exercised too.
#[test]
fn lockstep_run_reproduces_sim_with_a_dead_time_a_lag_and_noise_on_a_chirp() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(
        dir.path(),
        "delay",
        "[loop]\nduration_s = 3.0\n\
         [reference]\nkind = \"chirp\"\namplitude_mm = 40.0\nf0_hz = 0.5\nf1_hz = 2.0\n\
         [plant]\ndelay_s = 0.025\nactuator_lag_s = 0.08\nnoise_std_mm = 0.1\n",
    );
    let plant = finstack::Config::load(Some(&cfg)).unwrap().plant.params();
    assert_eq!(finstack::FinPlant::new(&plant, 0.01).delay_steps(), 3);
    check_lockstep_run(&cfg, "dly");
    let out = dir.path().join("replayed");
    run_ok(&mut run_cmd(&cfg, &out, &prefix("dlr")));
    assert_replays_exactly(&out);
}

/// Our processes still running with `needle` in their command line.
fn processes_with(needle: &str) -> Vec<u32> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        if let Ok(cmdline) = std::fs::read(e.path().join("cmdline")) {
            if String::from_utf8_lossy(&cmdline).contains(needle) && pid != std::process::id() {
                found.push(pid);
            }
        }
    }
    found
}

#[test]
fn sigterm_stops_the_whole_stack_in_order_with_valves_vented() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let pfx = prefix("t");
    let cfg_path = dir.path().join("long.toml");
    std::fs::write(&cfg_path, "name = \"long\"\n[loop]\nduration_s = 120.0\n").unwrap();
    let mut child = finstack(&["run", "--quiet", "--config"])
        .arg(&cfg_path)
        .args(["--ipc-prefix", &pfx, "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // wait until the controller is running (its telemetry reaches the logger's trajectory)
    let start = Instant::now();
    while std::fs::metadata(out.join("trajectory.csv")).map_or(0, |m| m.len()) < 2000 {
        assert!(start.elapsed() < Duration::from_secs(30), "stack did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: plain kill(2) on our child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let end = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < end, "finstack run did not stop after SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    let output = child.wait_with_output().unwrap();
    assert!(status.success(), "exit {status}: {}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(processes_with(out.to_str().unwrap()), Vec::<u32>::new(), "children left running");
    let summary = RunSummary::read(&out.join("summary.json")).expect("summary written on SIGTERM");
    // SIGTERM came well before the end: some cycles ran, fewer than the full run's
    // duration_s / period_s + 1 (120 s at 100 Hz: 12001).
    let full_run = finstack::Config::load(Some(&cfg_path)).unwrap().loop_.cycles();
    assert!(summary.cycles > 0 && summary.cycles < full_run, "{} of {full_run} cycles", summary.cycles);
    let valve = json(&out.join("valve.json"));
    assert_eq!(valve["vented_on_exit"], serde_json::Value::Bool(true));
    let (counts, last_valve) = mcap_contents(&out.join("recording.mcap"));
    let last_valve = last_valve.unwrap();
    assert_ne!(last_valve["flags"].as_u64().unwrap() & u64::from(valve_flags::SHUTDOWN_VENTED), 0);
    assert_eq!((last_valve["lower_v"].as_f64(), last_valve["upper_v"].as_f64()), (Some(0.0), Some(0.0)));
    // the logger stopped last: it recorded every command the controller sent
    let counters = &json(&out.join("controller.json"))["counters"];
    let commands = counters["cycles"].as_u64().unwrap() + counters["lockstep_stalls"].as_u64().unwrap();
    assert_eq!(counts["command"], commands);
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn a_bad_config_starts_nothing_and_exits_2() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[loop]\nperiod_s = -1.0\n").unwrap();
    let out = dir.path().join("run");
    let pfx = prefix("b");
    let res =
        finstack(&["run", "--config"]).arg(&bad).args(["--ipc-prefix", &pfx, "--out"]).arg(&out).output().unwrap();
    assert_eq!(res.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&res.stderr).contains("loop.period_s = -1: must satisfy period_s > 0"));
    assert!(!out.exists());
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
    let res = finstack(&["run", "--ipc-prefix", "no/slash"]).arg("--out").arg(&out).output().unwrap();
    assert_eq!(res.status.code(), Some(2), "{}", String::from_utf8_lossy(&res.stderr));
}

#[test]
fn processes_started_by_hand_form_the_same_stack() {
    // The four-terminal lab deployment of the README: same config, started in order.
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let pfx = prefix("h");
    let cfg_path = dir.path().join("short.toml");
    std::fs::write(&cfg_path, "name = \"short\"\n[loop]\nduration_s = 2.0\n").unwrap();
    let args = |c: &mut Command| {
        c.arg("--config").arg(&cfg_path).arg("--out").arg(&out).args(["--ipc-prefix", &pfx]);
    };
    let spawn = |name: &str| {
        let mut c = Command::new(bin(name));
        args(&mut c);
        let mut child = c.stdout(Stdio::piped()).spawn().unwrap();
        let mut line = String::new();
        std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
        assert!(line.starts_with("READY"), "{name}: {line:?}");
        child
    };
    let mut others: Vec<_> = ["fin-logger", "fin-plant", "fin-valve"].iter().map(|n| spawn(n)).collect();
    let mut c = Command::new(bin("fin-controller"));
    args(&mut c);
    run_ok(&mut c);
    for child in others.iter_mut().rev() {
        // SAFETY: plain kill(2) on our child.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        assert!(child.wait().unwrap().success());
    }
    let sim = dir.path().join("sim");
    run_ok(finstack(&["sim", "--config"]).arg(&cfg_path).arg("--out").arg(&sim));
    assert!(std::fs::read(out.join("trajectory.csv")).unwrap() == std::fs::read(sim.join("trajectory.csv")).unwrap());
    finstack::wire::ipc::remove_unused_domain(&pfx).unwrap();
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}
