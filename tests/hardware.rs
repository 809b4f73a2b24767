//! The hardware driver `fin-hw` against a device simulator: real Modbus/TCP on loopback to an
//! independent Modbus implementation (PyPI pymodbus, `tests/device_sim.py`) that runs the fin
//! model behind the register map of `[hardware]`.
//!
//! Checked: `finstack run --plant hardware` tracks the paper's sine; what the device received
//! is what the valve driver applied, and every published position is one the device answered;
//! a device outage (the simulator goes silent) and an unplugged link (the fault plan) make the
//! controller hold, the driver reconnect and write 0 V first, and control resume without a
//! kick; `--plant both` plus `finstack swap` moves the controller from the emulator to the
//! device at one cycle boundary; an unreachable device stops the run before anything starts;
//! the driver's loop makes no allocator call. Bounds are wide (the simulator is Python on a
//! shared machine); latencies are reported, never judged.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use finstack::data::summary::HardwareSection;
use finstack::rt::alloc::{self as rt_alloc, RtAllocator};
use finstack::wire::samples::{command_flags, valve_flags, StateSample, ValveSample};
use finstack::RunSummary;

mod common;
use common::*;

#[global_allocator]
static ALLOC: RtAllocator = RtAllocator;

const HOLD: u64 = command_flags::HOLD as u64;
/// The request time-out the tests give the driver: the Python simulator on a shared 2-core
/// machine answers in ~1 ms, with a p99 of ~5 ms under load (a real module is faster).
const TIMEOUT_MS: u64 = 8;
/// |r| bound after the first second: the paper's 5 mm with a wide margin for a Python device
/// on a loaded VM (measured here: 4–5 mm max, 2.2 mm rms).
const WIDE_ERROR_MM: f64 = 15.0;

/// A free TCP port on loopback (bound and released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The device simulator, stopped (SIGTERM) when dropped.
struct Sim {
    child: Guard,
    log: PathBuf,
}

impl Sim {
    fn start(cfg: &Path, port: u16, log: &Path) -> Sim {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("device_sim.py");
        let mut cmd = Command::new(python());
        cmd.arg(&script).arg("--config").arg(cfg).arg("--port").arg(port.to_string()).arg("--log").arg(log);
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
        let mut child = Guard(
            finstack::ops::child::spawn(&mut cmd, finstack::ops::child::Signal::KILL)
                .unwrap_or_else(|e| panic!("cannot run {} (set FINSTACK_PYTHON): {e}", python())),
        );
        let mut line = String::new();
        let _ = std::io::BufReader::new(child.0.stdout.take().unwrap()).read_line(&mut line);
        if !line.starts_with("READY") {
            let _ = child.0.kill();
            let mut err = String::new();
            let _ = std::io::Read::read_to_string(&mut child.0.stderr.take().unwrap(), &mut err);
            panic!(
                "device simulator did not start ({line:?}): {err}\nIt needs PyPI pymodbus: .ci/venv/bin/pip install \
                 pymodbus==3.16.1, then FINSTACK_PYTHON=.ci/venv/bin/python (bash .ci/run does this)"
            );
        }
        Sim { child, log: log.to_path_buf() }
    }

    fn signal(&self, sig: i32) {
        signal(&self.child.0, sig);
    }

    fn stop(mut self) -> Vec<Event> {
        signal(&self.child.0, libc::SIGTERM);
        wait_exit(&mut self.child.0, Duration::from_secs(10));
        read_log(&self.log)
    }
}

/// One line of the simulator's log.
#[derive(Debug, Clone, PartialEq)]
enum Event {
    Read { t_ns: u64, counts: i64 },
    Write { t_ns: u64, lower: u64, upper: u64 },
    Silent { t_ns: u64 },
    Back { t_ns: u64 },
}

fn read_log(path: &Path) -> Vec<Event> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let t_ns = f[1].parse().unwrap();
            match f[0] {
                "read" => Event::Read { t_ns, counts: f[2].parse().unwrap() },
                "write" => Event::Write { t_ns, lower: f[2].parse().unwrap(), upper: f[3].parse().unwrap() },
                "silent" => Event::Silent { t_ns },
                "back" => Event::Back { t_ns },
                other => panic!("unknown simulator event {other}"),
            }
        })
        .collect()
}

/// The paper's sine for `duration_s`, on the device at `port`.
fn hw_config(dir: &Path, name: &str, port: u16, duration_s: f64) -> PathBuf {
    let base = std::fs::read_to_string(config("paper-sine.toml"))
        .unwrap()
        .replace("name = \"paper-sine\"", "")
        .replace("duration_s = 10.0", &format!("duration_s = {duration_s}"));
    write_cfg(dir, name, &format!("{base}\n[hardware]\naddress = \"127.0.0.1:{port}\"\ntimeout_ms = {TIMEOUT_MS}\n"))
}

fn summary(out: &Path) -> RunSummary {
    RunSummary::read(&out.join("summary.json")).unwrap()
}

fn hardware_of(s: &RunSummary) -> &HardwareSection {
    s.hardware.as_ref().expect("a run with the hardware driver has a hardware section")
}

fn f64_of(v: &serde_json::Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or(f64::NAN)
}

fn u64_of(v: &serde_json::Value, key: &str) -> u64 {
    v[key].as_u64().unwrap()
}

/// `short` is a subsequence of `long`.
fn is_subsequence<T: PartialEq>(short: &[T], long: &[T]) -> bool {
    let mut it = long.iter();
    short.iter().all(|s| it.any(|l| l == s))
}

/// The device's registers were what the valve driver applied, in order (the newest of a
/// wake-up; 0 V writes of reconnects and silence aside), and every published position is one the
/// device answered, stamped when that read completed.
fn check_device_consistency(cfg: &finstack::Config, messages: &[(String, serde_json::Value)], events: &[Event]) {
    let h = &cfg.hardware;
    let reg = |v: f64| (v * h.valve_counts_per_volt).round() as u64;
    let applied: Vec<(u64, u64)> = topic(messages, "valve")
        .iter()
        .map(|v| (reg(f64_of(v, "lower_v")), reg(f64_of(v, "upper_v"))))
        .filter(|p| *p != (0, 0))
        .collect();
    let written: Vec<(u64, u64)> = events
        .iter()
        .filter_map(|e| match e {
            Event::Write { lower, upper, .. } => Some((*lower, *upper)),
            _ => None,
        })
        .filter(|p| *p != (0, 0))
        .collect();
    assert!(!written.is_empty(), "the device received valve writes");
    assert!(is_subsequence(&written, &applied), "every register write is an applied valve sample, in order");
    assert!(
        written.len() * 3 >= applied.len() * 2,
        "{} of {} applied valve samples reached the device",
        written.len(),
        applied.len()
    );

    let reads: Vec<(u64, f64)> = events
        .iter()
        .filter_map(|e| match e {
            Event::Read { t_ns, counts } => {
                Some((*t_ns, *counts as f64 * h.position_mm_per_count + h.position_offset_mm))
            }
            _ => None,
        })
        .collect();
    let states: Vec<serde_json::Value> =
        topic(messages, "state").into_iter().filter(|s| u64_of(s, "source_id") == u64::from(h.source_id)).collect();
    assert!(!states.is_empty());
    let mut i = 0;
    for s in &states {
        assert!(s["z_mm"].is_null() || f64_of(s, "z_mm").is_nan(), "hardware has no true z: {s}");
        let (y, t) = (f64_of(s, "y_mm"), u64_of(s, "sample_time_ns"));
        // The read that produced it: the next one in order with that value, answered before the
        // sample was stamped and at most one time-out earlier.
        let found = reads[i..].iter().position(|(t_read, y_read)| {
            (y_read - y).abs() < 1e-9 && *t_read <= t && t - t_read < TIMEOUT_MS * 1_000_000
        });
        let j = found.unwrap_or_else(|| panic!("state {s} matches no read the device answered after read {i}"));
        i += j + 1;
    }
}

#[test]
fn the_stack_tracks_the_paper_sine_through_modbus_tcp_on_loopback() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let cfg_path = hw_config(dir.path(), "hwsine", port, 4.0);
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let sim = Sim::start(&cfg_path, port, &dir.path().join("sim.log"));
    let pfx = prefix("hws");
    let out = dir.path().join("run");
    let mut cmd = finstack(&["run", "--quiet", "--plant", "hardware", "--ipc-prefix", &pfx, "--config"]);
    cmd.arg(&cfg_path).arg("--out").arg(&out);
    let printed = String::from_utf8(run_ok(&mut cmd).stdout).unwrap();
    let events = sim.stop();
    assert_eq!(shm_left(&pfx), Vec::<String>::new());

    let s = summary(&out);
    let t = &s.tracking;
    let hw = hardware_of(&s);
    assert!(t.rms_error_after_1s_mm < 5.0, "rms |r| = {} mm", t.rms_error_after_1s_mm);
    // after an outage the controller resumes where the reference has moved on: the bound on
    // the largest error holds for a run without one
    if hw.outages.is_empty() {
        assert!(t.max_abs_error_after_1s_mm < WIDE_ERROR_MM, "max |r| = {} mm", t.max_abs_error_after_1s_mm);
    }
    let cycles = cfg.loop_.cycles();
    // Most releases found a fresh state (a read that took longer than its time-out publishes
    // nothing; on a loaded machine the Python device is slow at times).
    assert!(
        hw.counters.states * 3 >= cycles * 2,
        "{} states for {cycles} cycles: {:?}",
        hw.counters.states,
        hw.counters
    );
    // A device that fell silent for longer than three time-outs in a row (the Python server
    // stalls on a loaded machine) is an outage: each must have ended in a reconnect.
    assert!(hw.outages.iter().all(|o| o.restored_ns.is_some()), "{hw:?}");
    assert_eq!(hw.counters.outages, hw.outages.len() as u64, "{hw:?}");
    assert!(hw.counters.reconnects >= hw.counters.outages, "{hw:?}");
    assert_eq!(hw.counters.rejected_non_finite + hw.counters.rejected_out_of_range, 0);
    assert!(hw.zeroed_on_exit, "0 V written when the driver stopped");
    // device_io: one value per completed request, in the summary, the table and the report.
    let io = &s.latency_ns.as_ref().unwrap()["device_io"];
    assert!(io.count >= hw.counters.states, "{io:?}");
    assert!(printed.contains("device_io") && printed.contains("hardware modbus-tcp"), "{printed}");
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("device_io") && html.contains("Hardware"), "report.html shows the device");
    assert!(out.join("device_io.hgrm").is_file());
    // The driver ran as fin-hw at SCHED_FIFO below the valve driver, when the machine allows it.
    let procs = &s.platform.as_ref().unwrap().processes;
    let (hw_rt, valve_rt) = (&procs["fin-hw"], &procs["fin-valve"]);
    if hw_rt.policy == "SCHED_FIFO" {
        assert!(hw_rt.priority < valve_rt.priority, "{hw_rt:?} vs {valve_rt:?}");
    }
    // Its loop allocated only where iceoryx2 connected a newly joined peer.
    let a = hw.loop_allocations.expect("fin-hw counts its loop's allocations");
    assert_eq!(a.rt_system_allocations, hw.counters.ipc_allocations, "{a:?} {:?}", hw.counters);
    assert_eq!(a.rt_system_frees, hw.counters.ipc_frees);

    let messages = mcap_messages(&out.join("recording.mcap"));
    for tel in topic(&messages, "telemetry") {
        let src = u64_of(&tel, "state_source_id");
        assert!(src == u64::from(cfg.hardware.source_id) || src == 0, "one source, the device: {tel}");
    }
    check_device_consistency(&cfg, &messages, &events);
}

#[test]
fn a_device_outage_holds_the_controller_and_control_resumes_without_a_kick() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let cfg_path = hw_config(dir.path(), "hwout", port, 6.0);
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let sim = Sim::start(&cfg_path, port, &dir.path().join("sim.log"));
    let pfx = prefix("hwo");
    let out = dir.path().join("run");
    // The device goes silent for 0.8 s at ~1.5 s (the simulator); at 4 s the fault plan pulls
    // the cable for 0.5 s.
    let mut run = Guard(
        finstack(&[
            "run",
            "--quiet",
            "--no-report",
            "--plant",
            "hardware",
            "--fault",
            "unplug:hardware@4",
            "--fault",
            "replug:hardware@4.5",
            "--ipc-prefix",
            &pfx,
            "--config",
        ])
        .arg(&cfg_path)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .spawn()
        .unwrap(),
    );
    wait_for_file(&out.join("trajectory.csv"), 8000, Duration::from_secs(30));
    sim.signal(libc::SIGUSR1);
    std::thread::sleep(Duration::from_millis(800));
    sim.signal(libc::SIGUSR2);
    assert!(wait_exit(&mut run.0, Duration::from_secs(40)).success());
    let events = sim.stop();

    let s = summary(&out);
    let hw = hardware_of(&s);
    // the two planned outages (more when the Python server also stalled on a loaded machine)
    assert!(hw.counters.outages >= 2, "{hw:?}");
    assert_eq!(hw.outages.len() as u64, hw.counters.outages);
    assert!(
        hw.outages.iter().any(|o| o.cause.contains("time-out") || o.cause.contains("closed")),
        "the silent device: {:?}",
        hw.outages
    );
    assert!(hw.outages.iter().any(|o| o.cause.contains("unplugged")), "the pulled cable: {:?}", hw.outages);
    assert!(hw.outages.iter().all(|o| o.restored_ns.is_some()), "both outages ended: {:?}", hw.outages);
    assert_eq!(hw.counters.reconnects, hw.counters.outages, "every outage ended in a reconnect");
    let injected = &s.faults.as_ref().unwrap().injected;
    assert!(injected[0].reaction.contains("holds") && injected[0].latency_ms.is_some(), "{injected:?}");
    assert!(injected[1].reaction.contains("resumes") && injected[1].latency_ms.is_some(), "{injected:?}");

    // On every reconnect the device's first write is 0 V to both channels.
    for o in &hw.outages {
        let first = events
            .iter()
            .find_map(|e| match e {
                Event::Write { t_ns, lower, upper } if *t_ns > o.lost_ns => Some((*lower, *upper)),
                _ => None,
            })
            .expect("writes after the outage");
        assert_eq!(first, (0, 0), "the first write after outage {o:?} is 0 V");
    }
    // The silence, from the device's side.
    let silent = events.iter().find_map(|e| if let Event::Silent { t_ns } = e { Some(*t_ns) } else { None }).unwrap();
    let back = events.iter().find_map(|e| if let Event::Back { t_ns } = e { Some(*t_ns) } else { None }).unwrap();

    let messages = mcap_messages(&out.join("recording.mcap"));
    let tel = topic(&messages, "telemetry");
    let stale_ns = u64::from(cfg.controller.stale_after_periods) * cfg.loop_.period_ns();
    // From stale_after_periods (+ the read lead) after the device fell silent until it answered
    // again, every cycle holds: u = 0, observer frozen.
    let held: Vec<&serde_json::Value> = tel
        .iter()
        .filter(|t| {
            let r = u64_of(t, "release_ns");
            r > silent + stale_ns + cfg.loop_.period_ns() && r < back
        })
        .collect();
    assert!(!held.is_empty());
    for t in &held {
        assert_ne!(u64_of(t, "flags") & HOLD, 0, "holds while the device is silent: {t}");
        assert_eq!(f64_of(t, "u_v"), 0.0);
        assert_eq!(t["z2_hat"], held[0]["z2_hat"], "observer frozen");
    }
    // Control resumes after each outage without a kick: ẑ1 re-seeded from y, and the error back
    // in the band within 50 cycles.
    let mut resumed = 0;
    for w in tel.windows(2) {
        if u64_of(&w[0], "flags") & HOLD != 0 && u64_of(&w[1], "flags") & HOLD == 0 {
            resumed += 1;
            let t = &w[1];
            let seed = (f64_of(t, "z1_hat_mm") - f64_of(t, "z_mm")).abs();
            assert!(seed < 5.0, "ẑ1 starts at y on resumption: {t}");
            let k = u64_of(t, "k");
            let next_hold = tel
                .iter()
                .filter(|x| u64_of(x, "k") > k && u64_of(x, "flags") & HOLD != 0)
                .map(|x| u64_of(x, "k"))
                .next()
                .unwrap_or(u64::MAX);
            for x in tel.iter().filter(|x| (k + 50..next_hold).contains(&u64_of(x, "k"))) {
                assert!(f64_of(x, "r_mm").abs() < WIDE_ERROR_MM, "no kick after resuming at k={k}: {x}");
            }
        }
    }
    assert!(resumed >= 2, "control resumed after both outages ({resumed})");
    check_device_consistency(&cfg, &messages, &events);
}

#[test]
fn finstack_swap_moves_the_controller_from_the_emulator_to_the_device_at_one_cycle() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let cfg_path = hw_config(dir.path(), "hwswap", port, 5.0);
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let sim = Sim::start(&cfg_path, port, &dir.path().join("sim.log"));
    let pfx = prefix("hwsw");
    let out = dir.path().join("run");
    let mut run = Guard(
        finstack(&["run", "--quiet", "--no-report", "--plant", "both", "--ipc-prefix", &pfx, "--config"])
            .arg(&cfg_path)
            .arg("--out")
            .arg(&out)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for_file(&out.join("trajectory.csv"), 10000, Duration::from_secs(30));
    let to = cfg.hardware.source_id.to_string();
    run_ok(&mut finstack(&["swap", "--to", &to, "--ipc-prefix", &pfx]));
    assert!(wait_exit(&mut run.0, Duration::from_secs(40)).success());
    let events = sim.stop();

    let messages = mcap_messages(&out.join("recording.mcap"));
    let tel = topic(&messages, "telemetry");
    let switches: Vec<&serde_json::Value> =
        tel.iter().filter(|t| u64_of(t, "flags") & u64::from(command_flags::SOURCE_SWITCH) != 0).collect();
    assert_eq!(switches.len(), 1, "exactly one switch cycle");
    let k_switch = u64_of(switches[0], "k");
    let (emulator, device) = (u64::from(cfg.plant.source_id), u64::from(cfg.hardware.source_id));
    for t in &tel {
        let (k, src) = (u64_of(t, "k"), u64_of(t, "state_source_id"));
        if src != 0 {
            assert_eq!(src, if k < k_switch { emulator } else { device }, "k={k}: switched at {k_switch}");
        }
        if f64_of(t, "t_s") >= 1.0 {
            assert!(f64_of(t, "r_mm").abs() < WIDE_ERROR_MM, "k={k} (switch at {k_switch}): {t}");
        }
    }
    assert_eq!(u64_of(switches[0], "flags") & HOLD, 0, "the switch cycle controls: {}", switches[0]);
    let s = summary(&out);
    assert_eq!(s.faults.as_ref().unwrap().source_switches, 1);
    assert!(s.platform.as_ref().unwrap().processes.contains_key("fin-plant"));
    let sources: std::collections::BTreeSet<u64> =
        topic(&messages, "state").iter().map(|s| u64_of(s, "source_id")).collect();
    assert_eq!(sources, [emulator, device].into_iter().collect());
    check_device_consistency(&cfg, &messages, &events);
}

#[test]
fn an_unreachable_device_or_a_bad_hardware_config_stops_the_run_before_anything_starts() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port(); // nothing listens there
    let cfg_path = hw_config(dir.path(), "hwnone", port, 2.0);
    let out = dir.path().join("run");
    let mut cmd = finstack(&["run", "--quiet", "--plant", "hardware", "--ipc-prefix", &prefix("hwn"), "--config"]);
    let run = cmd.arg(&cfg_path).arg("--out").arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(&format!("127.0.0.1:{port}")) && stderr.contains("unreachable"), "{stderr}");
    assert!(!out.join("recording.mcap").exists() && !out.join("controller.json").exists(), "nothing started");
    // Every [hardware] key is validated: field, value, rule, exit 2.
    let bad = write_cfg(
        dir.path(),
        "hwbad",
        "[hardware]\naddress = \"nowhere\"\nunit_id = 300\nsource_id = 0\ntimeout_ms = 0\nposition_register = 70000\n\
         position_mm_per_count = 0.0\nposition_offset_mm = nan\nvalve_registers = [0, 5]\nvalve_counts_per_volt = -1.0\n",
    );
    let check = finstack(&["check", "--config"]).arg(&bad).output().unwrap();
    let stderr = String::from_utf8_lossy(&check.stderr);
    assert_eq!(check.status.code(), Some(2), "{stderr}");
    for field in [
        "hardware.address = \"nowhere\"",
        "hardware.unit_id = 300",
        "hardware.source_id = 0",
        "hardware.timeout_ms = 0",
        "hardware.position_register = 70000",
        "hardware.position_mm_per_count = 0",
        "hardware.position_offset_mm = NaN",
        "hardware.valve_registers = [0, 5]",
        "hardware.valve_counts_per_volt = -1",
    ] {
        assert!(stderr.contains(field), "{field} is named: {stderr}");
    }
    let unknown = write_cfg(dir.path(), "hwunknown", "[hardware]\nbaud = 9600\n");
    let check = finstack(&["check", "--config"]).arg(&unknown).output().unwrap();
    assert_eq!(check.status.code(), Some(2));
    // A time-out that does not fit the period, and two sources with one id: exit 2 at `run`.
    let slow =
        write_cfg(dir.path(), "hwslow", &format!("[hardware]\naddress = \"127.0.0.1:{port}\"\ntimeout_ms = 10\n"));
    let run = finstack(&["run", "--plant", "hardware", "--config"]).arg(&slow).arg("--out").arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("hardware.timeout_ms = 10"), "{stderr}");
    let same = write_cfg(dir.path(), "hwsame", &format!("[hardware]\naddress = \"127.0.0.1:{port}\"\nsource_id = 1\n"));
    let run = finstack(&["run", "--plant", "both", "--config"]).arg(&same).arg("--out").arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("hardware.source_id = 1") && stderr.contains("plant.source_id"), "{stderr}");
    // unplug is for the hardware driver, in a run that has one.
    let plan = finstack(&["run", "--fault", "unplug:hardware@1", "--config"]).arg(&cfg_path).output().unwrap();
    assert_eq!(plan.status.code(), Some(2));
    let plan = finstack(&["run", "--fault", "unplug:plant@1"]).output().unwrap();
    assert_eq!(plan.status.code(), Some(2));
}

/// The allocator activity of the calling thread while `f` runs marked real-time.
fn counted<R>(f: impl FnOnce() -> R) -> (R, u64, u64) {
    let (a, fr) = (rt_alloc::rt_system_allocations(), rt_alloc::rt_system_frees());
    rt_alloc::enter_rt();
    let r = f();
    rt_alloc::leave_rt();
    (r, rt_alloc::rt_system_allocations() - a, rt_alloc::rt_system_frees() - fr)
}

#[test]
fn the_driver_loop_never_calls_the_system_allocator_even_through_an_outage_and_a_reconnect() {
    let _g = serial();
    // Negative control: a planted allocation and free are counted.
    let (_, allocs, frees) = counted(|| drop(std::hint::black_box(vec![0u8; 4096])));
    assert_eq!((allocs, frees), (1, 1), "the counters see the RT thread");

    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let cfg_path = hw_config(dir.path(), "hwalloc", port, 60.0);
    let mut cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    cfg.ipc.prefix = prefix("hwa");
    let sim = Sim::start(&cfg_path, port, &dir.path().join("sim.log"));
    let ipc = finstack::wire::ipc::Ipc::open(&cfg.ipc.prefix, "hw-alloc-test", cfg.fin.id).unwrap();
    let valves = ipc.publisher::<ValveSample>().unwrap();
    let states = ipc.subscriber::<StateSample>(64).unwrap();
    let mut device = finstack::stack::device::open(&cfg);
    finstack::stack::hardware::bring_up(device.as_mut()).unwrap();
    let mut driver = finstack::stack::hardware::HardwareDriver::new(&cfg, &ipc, device).unwrap();
    let period_ns = cfg.loop_.period_ns();
    let mut k = 0u64;
    let mut received = 0usize;
    let mut step = |driver: &mut finstack::stack::hardware::HardwareDriver| {
        // The valve driver's part, outside the measured region.
        let now = finstack::rt::now_ns();
        let u = 2.0 * ((k as f64) * 0.05).sin();
        let (lower_v, upper_v) = if u > 0.0 { (u, 0.0) } else { (0.0, -u) };
        let v = ValveSample {
            seq: k,
            command_k: k,
            release_ns: now - now % period_ns,
            applied_ns: now,
            lower_v,
            upper_v,
            u_cmd_v: u,
            source_id: 1,
            flags: valve_flags::FROM_COMMAND,
        };
        valves.publish(v).unwrap();
        k += 1;
        // One read release per call: the driver steps (on the valve sample, then until its
        // read clock comes round).
        let released =
            |d: &finstack::stack::hardware::HardwareDriver| d.counters().reads + d.counters().reads_while_down;
        let before = released(driver);
        let (mut a, mut f) = (0, 0);
        while released(driver) == before {
            let (r, da, df) = counted(|| driver.step());
            r.unwrap();
            a += da;
            f += df;
        }
        received += states.drain(|_| {}).unwrap();
        (a, f)
    };
    // Warm-up: the test's ports connect to the driver's.
    for _ in 0..30 {
        step(&mut driver);
    }
    let mut total = (0, 0);
    let mut add = |(a, f): (u64, u64)| {
        total.0 += a;
        total.1 += f;
    };
    for _ in 0..100 {
        add(step(&mut driver));
    }
    // The device goes silent: reads time out, the link is handed to the reconnect thread, which
    // mends it once the device answers again.
    sim.signal(libc::SIGUSR1);
    for _ in 0..40 {
        add(step(&mut driver));
    }
    sim.signal(libc::SIGUSR2);
    let end = std::time::Instant::now() + Duration::from_secs(10);
    while driver.counters().reconnects == 0 && std::time::Instant::now() < end {
        add(step(&mut driver));
    }
    for _ in 0..100 {
        add(step(&mut driver));
    }
    let c = driver.counters();
    driver.finish();
    let _ = sim.stop();
    assert_eq!(total, (0, 0), "system-allocator calls and frees in the driver's loop; {c:?}");
    assert!(c.outages >= 1 && c.reconnects == c.outages, "the silence broke the link, which was mended: {c:?}");
    assert!(c.timed_out_reads > 0 && c.reads_while_down > 0, "{c:?}");
    assert!(received as u64 >= c.states.saturating_sub(1) && c.states > 200, "states: {received} received, {c:?}");
    drop(driver);
    drop((valves, states, ipc));
    let _ = finstack::wire::ipc::remove_unused_domain(&cfg.ipc.prefix);
}
