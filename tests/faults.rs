//! Fault tolerance with real processes and real signals: any one process may die or be
//! replaced while the loop runs; nothing is lost silently and the fin is left safe.
//!
//! Checks are on behaviour, counted in cycles and samples from the recording (the emulated
//! model time is exact); wall-clock reaction times are measured by `finstack run --fault` and
//! reported in the README, not judged here. Tolerances: "normal band" is the paper's 5 mm;
//! "resumes within 0.5 s" is 50 cycles of model time.

use std::ffi::OsStr;
use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use finstack::data::summary::FaultSection;
use finstack::rt::now_ns;
use finstack::wire::ipc::Ipc;
use finstack::wire::samples::{command_flags, valve_flags, CommandSample, StateSample};
use finstack::RunSummary;

use crate::common::*;

const HOLD: u64 = command_flags::HOLD as u64;

fn flags(v: &serde_json::Value) -> u64 {
    v["flags"].as_u64().unwrap()
}

fn faults_of(dir: &Path) -> FaultSection {
    let s = RunSummary::read(&dir.join("summary.json")).unwrap();
    s.faults.expect("a run has a faults section")
}

/// `finstack run` with faults; returns the run directory.
fn run_with_faults(dir: &Path, cfg: &Path, pfx: &str, faults: &[&str]) -> std::path::PathBuf {
    let out = dir.join("run");
    let mut cmd = finstack(&["run", "--quiet", "--ipc-prefix", pfx, "--config"]);
    cmd.arg(cfg).arg("--out").arg(&out);
    for f in faults {
        cmd.args(["--fault", f]);
    }
    run_ok(&mut cmd);
    assert_eq!(shm_left(pfx), Vec::<String>::new());
    out
}

#[test]
fn a_dead_plant_makes_the_controller_hold_and_a_new_one_resumes_without_a_kick() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(
        dir.path(),
        "plantfault",
        &std::fs::read_to_string(config("paper-sine.toml"))
            .unwrap()
            .replace("name = \"paper-sine\"", "")
            .replace("duration_s = 10.0", "duration_s = 6.0"),
    );
    let pfx = prefix("pk");
    let out = run_with_faults(dir.path(), &cfg, &pfx, &["kill:plant@2", "restart:plant@3"]);
    let tel = topic(&mcap_messages(&out.join("recording.mcap")), "telemetry");
    let first_hold = tel.iter().position(|t| flags(t) & HOLD != 0).expect("the controller held");
    let resumed = first_hold + tel[first_hold..].iter().position(|t| flags(t) & HOLD == 0).expect("control resumed");
    // Within stale_after_periods (3) cycles of the last state the controller holds.
    let faults = faults_of(&out);
    let kill = &faults.injected[0];
    assert!(kill.cycles.expect("hold observed") <= 3, "{kill:?}");
    for t in &tel[first_hold..resumed] {
        assert_eq!(t["u_v"].as_f64(), Some(0.0), "hold commands u = 0: {t}");
        // the observer is frozen while holding
        assert_eq!(t["z2_hat"], tel[first_hold]["z2_hat"]);
    }
    // No kick on resumption: the error is back in the 5 mm band within 0.5 s (50 cycles).
    let k_resume = tel[resumed]["k"].as_u64().unwrap();
    for t in tel.iter().filter(|t| t["k"].as_u64().unwrap() >= k_resume + 50) {
        let r = t["r_mm"].as_f64().unwrap();
        assert!(r.abs() < 5.0, "k={} r={r}", t["k"]);
    }
    assert!(tel.iter().all(|t| t["u_v"].as_f64().is_some_and(f64::is_finite)));
    // The recording holds what the controller did through the fault plan: hold and re-seed.
    assert_replays_exactly(&out);
}

#[test]
fn hot_swap_to_a_lagged_emulator_mid_run_keeps_tracking() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // Lockstep: both emulators step on every valve sample (the second joins the controller's
    // cycle), so host stalls delay cycles but cannot change what they compute.
    let base = std::fs::read_to_string(config("paper-sine.toml"))
        .unwrap()
        .replace("name = \"paper-sine\"", "")
        .replace("duration_s = 10.0", "duration_s = 6.0");
    let cfg = write_cfg(dir.path(), "swap", &base);
    let lagged = write_cfg(
        dir.path(),
        "lagged",
        &base.replace("L_mm = 35.0", "L_mm = 35.0\nactuator_lag_s = 0.02\nsource_id = 2"),
    );
    let pfx = prefix("sw");
    let out = dir.path().join("run");
    let mut stack = Guard(
        finstack(&["run", "--quiet", "--ipc-prefix", &pfx, "--fault", "term:plant@4", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&out)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for_file(&out.join("trajectory.csv"), 8000, Duration::from_secs(30)); // ~1.5 s of cycles
    let second = start_process(
        "fin-plant",
        &[
            OsStr::new("--config"),
            lagged.as_os_str(),
            OsStr::new("--out"),
            out.as_os_str(),
            OsStr::new("--ipc-prefix"),
            OsStr::new(&pfx),
        ],
    );
    std::thread::sleep(Duration::from_millis(300));
    run_ok(&mut finstack(&["swap", "--to", "2", "--ipc-prefix", &pfx]));
    assert!(wait_exit(&mut stack.0, Duration::from_secs(30)).success());
    let mut second = second;
    signal(&second.0, libc::SIGTERM);
    assert!(wait_exit(&mut second.0, Duration::from_secs(10)).success());
    let _ = finstack::wire::ipc::remove_unused_domain(&pfx);

    let messages = mcap_messages(&out.join("recording.mcap"));
    let tel = topic(&messages, "telemetry");
    let switches: Vec<&serde_json::Value> =
        tel.iter().filter(|t| flags(t) & u64::from(command_flags::SOURCE_SWITCH) != 0).collect();
    assert_eq!(switches.len(), 1, "exactly one switch cycle");
    let k_switch = switches[0]["k"].as_u64().unwrap();
    for t in &tel {
        let k = t["k"].as_u64().unwrap();
        let src = t["state_source_id"].as_u64().unwrap();
        assert_eq!(src, if k < k_switch { 1 } else { 2 }, "k={k}: one source per cycle, switched at {k_switch}");
        if t["t_s"].as_f64().unwrap() >= 1.0 && k != k_switch {
            let r = t["r_mm"].as_f64().unwrap();
            assert!(r.abs() < 5.0, "k={k} (switch at {k_switch}): r = {r}");
        }
    }
    // The switch cycle was an ordinary control cycle, at a cycle boundary: an ADRC step on
    // source 2's state (not a hold), with no cycle lost around it, and the valves applied
    // exactly the command it computed. (How long it took is host timing: summary.json
    // reports it, this test does not judge it.)
    let sw = switches[0];
    assert_eq!(flags(sw) & HOLD, 0, "the switch cycle controls, it does not hold: {sw}");
    let ks: std::collections::BTreeSet<u64> = tel.iter().map(|t| t["k"].as_u64().unwrap()).collect();
    assert!(ks.contains(&(k_switch - 1)) && ks.contains(&(k_switch + 1)), "cycles around the switch at {k_switch}");
    let applied = topic(&messages, "valve")
        .into_iter()
        .find(|v| v["command_k"].as_u64() == Some(k_switch) && flags(v) & u64::from(valve_flags::FROM_COMMAND) != 0)
        .expect("the valve driver applied the switch cycle's command");
    assert_eq!(applied["u_cmd_v"], sw["u_v"], "the valves got what the switch cycle computed");
    // No kick: ẑ1 is re-seeded to the new source's y, so the error stays within the
    // reference's own amplitude (a very wide bound; the 5 mm band holds from the next cycle).
    let amplitude_mm = match finstack::Config::load(Some(&cfg)).unwrap().reference {
        finstack::ReferenceConfig::Sine { amplitude_mm, .. } => amplitude_mm,
        other => panic!("paper-sine is a sine: {other:?}"),
    };
    let r_switch = sw["r_mm"].as_f64().unwrap();
    assert!(r_switch.abs() < amplitude_mm, "switch cycle r = {r_switch} mm");
    // the recording holds both sources
    let sources: std::collections::BTreeSet<u64> =
        topic(&messages, "state").iter().map(|s| s["source_id"].as_u64().unwrap()).collect();
    assert_eq!(sources, [1, 2].into_iter().collect());
    assert_eq!(faults_of(&out).source_switches, 1);
    // ... and replays through the swap exactly.
    assert_replays_exactly(&out);
}

#[test]
fn a_dead_valve_driver_is_flagged_the_plant_sees_0_v_and_a_restarted_one_resumes() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "valvefault", "[loop]\nduration_s = 5.0\n[plant]\nmode = \"freerun\"\n");
    let pfx = prefix("vk");
    let out = run_with_faults(dir.path(), &cfg, &pfx, &["kill:valve@2", "restart:valve@3"]);
    let messages = mcap_messages(&out.join("recording.mcap"));
    let tel = topic(&messages, "telemetry");
    let no_act = u64::from(command_flags::NO_ACTUATION);
    let first = tel.iter().position(|t| flags(t) & no_act != 0).expect("missing actuation flagged");
    let back = first + tel[first..].iter().position(|t| flags(t) & no_act == 0).expect("actuation returns");
    // The flag clears once the restarted driver acknowledges (a later host stall of more than
    // stale_after_periods may flag a cycle again, so: nearly all, and the last, are clear).
    let after = &tel[back..];
    let flagged = after.iter().filter(|t| flags(t) & no_act != 0).count();
    assert!(flagged * 20 <= after.len(), "{flagged} of {} cycles still flagged", after.len());
    assert_eq!(flags(after.last().unwrap()) & no_act, 0);
    // while the driver is gone (from the flag until the restarted driver's first output),
    // the emulator holds u_eff at 0 V
    let t_first = tel[first]["release_ns"].as_u64().unwrap();
    let t_back = topic(&messages, "valve")
        .iter()
        .map(|v| (v["applied_ns"].as_u64().unwrap(), flags(v)))
        .find(|(t, f)| *t > t_first && f & u64::from(valve_flags::FROM_COMMAND) != 0)
        .expect("the restarted driver applies commands")
        .0;
    let silent: Vec<f64> = topic(&messages, "state")
        .iter()
        .filter(|s| (t_first + 20_000_000..t_back).contains(&s["sample_time_ns"].as_u64().unwrap()))
        .map(|s| s["u_eff_v"].as_f64().unwrap())
        .collect();
    assert!(!silent.is_empty() && silent.iter().all(|u| *u == 0.0), "{silent:?}");
    let f = faults_of(&out);
    assert!(f.missing_actuation_cycles > 0);
    assert!(f.injected.iter().all(|r| r.latency_ms.is_some()), "{:?}", f.injected);
}

#[test]
fn a_dead_controller_vents_the_valves_and_a_second_controller_is_refused() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "ctlfault", "[loop]\nduration_s = 4.0\n");
    let pfx = prefix("ck");
    let out = dir.path().join("run");
    let mut stack = Guard(
        finstack(&[
            "run",
            "--quiet",
            "--ipc-prefix",
            &pfx,
            "--fault",
            "kill:controller@2",
            "--fault",
            "restart:controller@2.5",
            "--config",
        ])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .spawn()
        .unwrap(),
    );
    wait_for_file(&out.join("trajectory.csv"), 4000, Duration::from_secs(30));
    // a second controller for the same fin refuses to start
    let res = std::process::Command::new(bin("fin-controller"))
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("second"))
        .args(["--ipc-prefix", &pfx])
        .output()
        .unwrap();
    assert!(!res.status.success());
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(stderr.contains("is owned by another stack"), "{stderr}");
    assert!(wait_exit(&mut stack.0, Duration::from_secs(30)).success());
    assert_eq!(shm_left(&pfx), Vec::<String>::new());

    let messages = mcap_messages(&out.join("recording.mcap"));
    let valve = topic(&messages, "valve");
    let vented: Vec<&serde_json::Value> =
        valve.iter().filter(|v| flags(v) & u64::from(valve_flags::WATCHDOG_VENTED) != 0).collect();
    assert!(!vented.is_empty(), "the watchdog vented");
    assert!(vented.iter().all(|v| v["lower_v"].as_f64() == Some(0.0) && v["upper_v"].as_f64() == Some(0.0)));
    let f = faults_of(&out);
    assert!(f.watchdog_trips >= 1);
    let restarted = &f.injected[1];
    assert!(restarted.latency_ms.is_some(), "the restarted controller commanded again: {restarted:?}");
    // the watchdog vent came within watchdog_periods (3) plus one of the last command,
    // counted in valve samples: every vent follows a command-free gap, never a command
    let last_cmd_before = valve
        .iter()
        .take_while(|v| flags(v) & u64::from(valve_flags::WATCHDOG_VENTED) == 0)
        .filter(|v| flags(v) & u64::from(valve_flags::FROM_COMMAND) != 0)
        .last()
        .unwrap();
    let gap_ns = vented[0]["applied_ns"].as_u64().unwrap() - last_cmd_before["applied_ns"].as_u64().unwrap();
    assert!(gap_ns >= 3 * 10_000_000, "vented only after watchdog_periods without a command ({gap_ns} ns)");
}

#[test]
fn a_dead_logger_loses_only_what_the_summary_counts() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "logfault", "[loop]\nduration_s = 4.0\n");
    let pfx = prefix("lk");
    let out = run_with_faults(dir.path(), &cfg, &pfx, &["kill:logger@1.5", "restart:logger@2"]);
    let f = faults_of(&out);
    assert_eq!(f.logger_segments, 2);
    assert!(out.join("recording.1.mcap").exists() && out.join("trajectory.1.csv").exists());
    let cycles = json(&out.join("controller.json"))["counters"]["cycles"].as_u64().unwrap();
    for t in ["command", "telemetry"] {
        assert_eq!(f.recorded_samples[t] + f.lost_samples[t], cycles, "{t}: recorded + lost = sent");
        assert!(f.lost_samples[t] > 0, "{t}: the kill lost something");
    }
    assert!(f.recording_gaps.iter().all(|g| g.before_ns > g.after_ns && g.lost > 0));
    // what the summary calls recorded is what the two files hold (less history re-delivered)
    let mut distinct = std::collections::BTreeSet::new();
    for file in ["recording.mcap", "recording.1.mcap"] {
        for v in topic(&mcap_messages(&out.join(file)), "command") {
            distinct.insert(v["seq"].as_u64().unwrap());
        }
    }
    assert_eq!(distinct.len() as u64, f.recorded_samples["command"]);
}

#[test]
fn bad_state_samples_are_rejected_and_never_reach_the_valves() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // The test is the hardware driver: its node is registered, as a lab registers its own.
    let cfg_path = write_cfg(
        dir.path(),
        "bad",
        "[loop]\nduration_s = 2.0\n[plant]\nmode = \"freerun\"\n[controller]\nstate_nodes = [\"test-driver\"]\n",
    );
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let pfx = prefix("fbs");
    let out = dir.path().join("run");
    let args = [
        OsStr::new("--config"),
        cfg_path.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
        OsStr::new("--ipc-prefix"),
        OsStr::new(&pfx),
    ];
    let ipc = Ipc::open(&pfx, "test-driver", 0).unwrap();
    let states = ipc.publisher::<StateSample>().unwrap();
    // Holds every command of the run: the subscriber exists before the controller starts.
    let commands = ipc.subscriber::<CommandSample>(1024).unwrap();
    assert!(cfg.loop_.cycles() <= 1024, "the command buffer holds the whole run");
    let valve = start_process("fin-valve", &args);
    // Nothing is published before the controller's READY line: READY means its state
    // subscriber exists, so from then on every sample lands in its buffer. Published earlier,
    // only the newest would reach it (history 1) and a bad one could vanish unseen.
    let mut controller = start_process("fin-controller", &args);
    let good =
        |seq: u64| StateSample { seq, k: seq, sample_time_ns: now_ns(), y_mm: 3.0, source_id: 1, ..Default::default() };
    // (publication index, what is wrong with it, the counter that must count it)
    type Spoil = fn(&mut StateSample);
    let bad: [(u64, Spoil, &str); 5] = [
        (50, |s| s.y_mm = f64::NAN, "non_finite"),
        (60, |s| s.y_mm = f64::INFINITY, "non_finite"),
        (70, |s| s.y_mm = -1.0e6, "out_of_range"),
        (80, |s| s.seq = 3, "sequence_backwards"), // same publisher, seq goes back
        (90, |s| s.sample_time_ns += 5_000_000_000, "from_future"),
    ];
    let mut received: Vec<CommandSample> = Vec::new();
    let last = |received: &[CommandSample]| received.last().is_some_and(|c| c.flags & command_flags::LAST != 0);
    let give_up = std::time::Instant::now() + Duration::from_secs(60);
    // One state per period until the controller's last cycle. After each bad sample and the
    // good one behind it, wait until a command used that good one: the controller has then
    // drained the bad sample too (samples arrive in order), so a host stall cannot make the
    // buffer overwrite it unseen.
    let mut seq = 0u64;
    let mut confirm: Option<u64> = None;
    while !last(&received) {
        assert!(std::time::Instant::now() < give_up, "the controller did not finish: {} commands", received.len());
        let mut s = good(seq);
        if let Some(&(_, spoil, _)) = bad.iter().find(|(i, ..)| *i == seq) {
            spoil(&mut s);
            confirm = Some(seq + 1);
        }
        states.publish(s).unwrap();
        seq += 1;
        std::thread::sleep(Duration::from_nanos(cfg.loop_.period_ns()));
        commands.drain(|c| received.push(c)).unwrap();
        if confirm.is_some_and(|c| c < seq) {
            let wanted = confirm.take().unwrap();
            while !received.iter().any(|c| c.state_seq != u64::MAX && c.state_seq >= wanted) {
                assert!(std::time::Instant::now() < give_up, "no command used state {wanted}");
                commands.wait(Duration::from_millis(50)).unwrap();
                commands.drain(|c| received.push(c)).unwrap();
            }
        }
    }
    assert!(wait_exit(&mut controller.0, Duration::from_secs(10)).success());
    let mut valve = valve;
    signal(&valve.0, libc::SIGTERM);
    assert!(wait_exit(&mut valve.0, Duration::from_secs(10)).success());
    commands.drain(|c| received.push(c)).unwrap();
    drop((states, commands, ipc));
    let _ = finstack::wire::ipc::remove_unused_domain(&pfx);

    let counters = &json(&out.join("controller.json"))["counters"];
    let rejected = &counters["rejected_states"];
    for (_, _, reason) in &bad {
        let expected = bad.iter().filter(|(.., r)| r == reason).count() as u64;
        assert_eq!(rejected[reason].as_u64(), Some(expected), "{reason}: {rejected}");
    }
    assert_eq!(rejected["too_many_sources"].as_u64(), Some(0), "{rejected}");
    // The loop ran to its end through the bad samples: one command per cycle (freerun has
    // no lockstep stalls), and every release 0..=last_k = duration_s / period_s either ran
    // or was counted as skipped.
    let cycles = counters["cycles"].as_u64().unwrap();
    let skipped = counters["skipped_periods"].as_u64().unwrap();
    assert_eq!(received.len() as u64, cycles, "one command per cycle");
    assert!(cycles <= cfg.loop_.cycles() && cycles + skipped >= cfg.loop_.cycles(), "{counters}");
    assert!(received.iter().all(|c| c.u_v.is_finite()), "no bad state turned into a command");
    assert_eq!(
        json(&out.join("valve.json"))["counters"]["rejected"].as_u64(),
        Some(0),
        "no bad command reached the valves"
    );
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn a_sigkilled_stack_leaves_nothing_that_stops_the_next_one() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "crash", "[loop]\nduration_s = 30.0\n");
    let out = dir.path().join("crashed");
    let pfx = prefix("kk");
    let args = [
        OsStr::new("--config"),
        cfg.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
        OsStr::new("--ipc-prefix"),
        OsStr::new(&pfx),
    ];
    let mut procs: Vec<Guard> =
        ["fin-logger", "fin-plant", "fin-valve"].iter().map(|n| start_process(n, &args)).collect();
    procs.push(Guard(
        std::process::Command::new(bin("fin-controller")).args(args).stdout(Stdio::null()).spawn().unwrap(),
    ));
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));
    for p in &mut procs {
        signal(&p.0, libc::SIGKILL);
        let _ = p.0.wait();
    }
    assert!(!shm_left(&pfx).is_empty(), "a SIGKILL leaves resources behind (else this test proves nothing)");
    let short = write_cfg(dir.path(), "after", "[loop]\nduration_s = 1.0\n");
    run_ok(
        finstack(&["run", "--quiet", "--ipc-prefix", &pfx, "--config"])
            .arg(&short)
            .arg("--out")
            .arg(dir.path().join("after")),
    );
    assert_eq!(shm_left(&pfx), Vec::<String>::new(), "the next start cleaned up");
}

#[test]
fn two_stacks_with_different_prefixes_do_not_interfere() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "twin", "[loop]\nduration_s = 3.0\n");
    let (pa, pb) = (prefix("ta"), prefix("tb"));
    let spawn = |p: &str, out: &str| {
        Guard(
            finstack(&["run", "--quiet", "--ipc-prefix", p, "--config"])
                .arg(&cfg)
                .arg("--out")
                .arg(dir.path().join(out))
                .stdout(Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let (mut a, mut b) = (spawn(&pa, "a"), spawn(&pb, "b"));
    assert!(wait_exit(&mut a.0, Duration::from_secs(60)).success());
    assert!(wait_exit(&mut b.0, Duration::from_secs(60)).success());
    run_ok(finstack(&["sim", "--config"]).arg(&cfg).arg("--out").arg(dir.path().join("sim")));
    let sim = std::fs::read(dir.path().join("sim/trajectory.csv")).unwrap();
    for out in ["a", "b"] {
        let traj = std::fs::read(dir.path().join(out).join("trajectory.csv")).unwrap();
        assert!(traj == sim, "stack {out} differs from sim");
        let f = faults_of(&dir.path().join(out));
        assert_eq!(f.lost_samples.values().sum::<u64>(), 0);
        // lockstep: the plant publishes k = 0, then one state per command; every one of the
        // duration_s / period_s + 1 cycles commands once (3 s at 100 Hz: 301 + 1 = 302). A
        // state of the other stack's plant would make it more.
        let states = finstack::Config::load(Some(&cfg)).unwrap().loop_.cycles() + 1;
        assert_eq!(f.recorded_samples["state"], states, "{out} saw only its own plant");
    }
    assert_eq!(shm_left(&pa), Vec::<String>::new());
    assert_eq!(shm_left(&pb), Vec::<String>::new());
}
