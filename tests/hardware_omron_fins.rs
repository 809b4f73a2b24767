//! The hardware driver `fin-hw` with the `omron-fins` backend against a FINS/UDP simulator of a
//! CJ1 PLC (`tests/omron_fins_sim.py`: CIO memory, the DA08V/AD081-V1 words of
//! `[hardware.omron_fins]`, the fin model behind them), on loopback.
//!
//! Checked: `finstack run --plant hardware` tracks the paper's sine through FINS; the set values
//! the PLC received are what the valve driver applied and every published position is one it
//! answered; an independent FINS client (PyPI `fins`) reads back the words finstack wrote, and
//! finstack reads the position the model makes of words that client wrote, the same counts as
//! the client reads; every `[hardware.omron_fins]` key is validated (exit 2 naming it); an
//! unreachable PLC stops the run before anything starts; the driver's loop makes no allocator
//! call through an outage and a reconnect. Latencies are reported, never judged.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use finstack::config::{AnalogRange, OmronFinsConfig};
use finstack::rt::alloc as rt_alloc;
use finstack::stack::device::omron_fins::{unit_word, AnalogScale};
use finstack::stack::device::{Health, Position};
use finstack::wire::samples::{valve_flags, StateSample, ValveSample};
use finstack::RunSummary;

use crate::common::*;

/// The request time-out the tests give the driver (the simulator is Python on a shared 2-core
/// machine, as in tests/hardware.rs).
const TIMEOUT_MS: u64 = 8;
/// |r| bound after the first second: the paper's 5 mm with a wide margin for a Python device on
/// a loaded VM (as tests/hardware.rs).
const WIDE_ERROR_MM: f64 = 15.0;
/// Counts by which Python's and Rust's rounding of the same conversion may differ (Python
/// rounds half to even).
const ROUNDING_COUNTS: i64 = 1;

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The PLC simulator, stopped (SIGTERM) when dropped.
struct Sim {
    child: Guard,
    log: PathBuf,
}

impl Sim {
    fn start(cfg: &Path, port: u16, log: &Path) -> Sim {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("omron_fins_sim.py");
        let mut cmd = Command::new(python());
        cmd.arg(&script).arg("--config").arg(cfg).arg("--port").arg(port.to_string()).arg("--log").arg(log);
        let child = crate::common::device::spawn_ready(&mut cmd, "FINS simulator", "");
        Sim { child, log: log.to_path_buf() }
    }

    fn signal(&self, sig: i32) {
        signal(&self.child.0, sig);
    }

    fn events(&self) -> Vec<Event> {
        read_log(&self.log)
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
    Write { t_ns: u64, lower: i64, upper: i64 },
    Silent,
    Back,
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
                "silent" => Event::Silent,
                "back" => Event::Back,
                other => panic!("unknown simulator event {other}"),
            }
        })
        .collect()
}

/// The paper's sine for `duration_s` through the FINS backend, the PLC at `port`.
fn fins_config(dir: &Path, name: &str, port: u16, duration_s: f64) -> PathBuf {
    let base = std::fs::read_to_string(config("paper-sine.toml"))
        .unwrap()
        .replace("name = \"paper-sine\"", "")
        .replace("duration_s = 10.0", &format!("duration_s = {duration_s}"));
    write_cfg(
        dir,
        name,
        &format!(
            "{base}\n[hardware]\nbackend = \"omron-fins\"\naddress = \"127.0.0.1:{port}\"\ntimeout_ms = {TIMEOUT_MS}\n\n\
             [hardware.omron_fins]\nlocal_port = 0\nda_unit = 2\nvalve_outputs = [4, 3]\nad_unit = 5\nposition_input = 7\n"
        ),
    )
}

/// Runs the PyPI `fins` client (`tests/omron_fins_client.py`) on the simulator at `port`, as
/// node `pc_node + 1` (not finstack's); returns its JSON.
fn fins_client(port: u16, c: &OmronFinsConfig, ops: &[String]) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("omron_fins_client.py");
    let out = Command::new(python())
        .arg(&script)
        .args(["--port", &port.to_string(), "--plc-node", &c.plc_node.to_string()])
        .args(["--pc-node", &(c.pc_node % 254 + 1).to_string()])
        .args(ops)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {} (set FINSTACK_PYTHON): {e}", python()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("ModuleNotFoundError"),
        "{} lacks PyPI fins: {stderr}\nInstall it: .ci/venv/bin/pip install fins, then \
         FINSTACK_PYTHON=.ci/venv/bin/python (bash .ci/run does this)",
        python()
    );
    assert!(out.status.success(), "the fins client failed: {stderr}");
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The words the client read, in order.
fn client_reads(v: &serde_json::Value) -> Vec<Vec<i64>> {
    v["reads"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r[1].as_array().unwrap().iter().map(|x| x.as_i64().unwrap()).collect())
        .collect()
}

fn f64_of(v: &serde_json::Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or(f64::NAN)
}

fn u64_of(v: &serde_json::Value, key: &str) -> u64 {
    v[key].as_u64().unwrap()
}

fn is_subsequence<T: PartialEq>(short: &[T], long: &[T]) -> bool {
    let mut it = long.iter();
    short.iter().all(|s| it.any(|l| l == s))
}

/// The PLC's DA words were what the valve driver applied, in order (0 V writes aside), and every
/// published position is one the PLC answered, in order, stamped when the read's request left:
/// at most one time-out before the simulator answered it.
fn check_device_consistency(cfg: &finstack::Config, messages: &[(String, serde_json::Value)], events: &[Event]) {
    let c = &cfg.hardware.omron_fins;
    let da = AnalogScale::new(c.da_range, c.da_resolution);
    let ad = AnalogScale::new(c.ad_range, c.ad_resolution);
    let set = |v: f64| i64::from(da.counts(v) as i16);
    let applied: Vec<(i64, i64)> = topic(messages, "valve")
        .iter()
        .map(|v| (set(f64_of(v, "lower_v")), set(f64_of(v, "upper_v"))))
        .filter(|p| *p != (0, 0))
        .collect();
    let written: Vec<(i64, i64)> = events
        .iter()
        .filter_map(|e| match e {
            Event::Write { lower, upper, .. } => Some((*lower, *upper)),
            _ => None,
        })
        .filter(|p| *p != (0, 0))
        .collect();
    assert!(!written.is_empty(), "the PLC received valve writes");
    assert!(is_subsequence(&written, &applied), "every DA write is an applied valve sample, in order");
    assert!(
        written.len() * 3 >= applied.len() * 2,
        "{} of {} applied valve samples reached the PLC",
        written.len(),
        applied.len()
    );
    let reads: Vec<(u64, f64)> = events
        .iter()
        .filter_map(|e| match e {
            Event::Read { t_ns, counts } => {
                Some((*t_ns, ad.volts(*counts as i16 as u16) * c.position_mm_per_volt + c.position_offset_mm))
            }
            _ => None,
        })
        .collect();
    let states: Vec<serde_json::Value> = topic(messages, "state")
        .into_iter()
        .filter(|s| u64_of(s, "source_id") == u64::from(cfg.hardware.source_id))
        .collect();
    assert!(!states.is_empty());
    let mut i = 0;
    for s in &states {
        let (y, t) = (f64_of(s, "y_mm"), u64_of(s, "sample_time_ns"));
        let found = reads[i..].iter().position(|(t_read, y_read)| {
            (y_read - y).abs() < 1e-9 && *t_read >= t && t_read - t < TIMEOUT_MS * 1_000_000
        });
        let j = found.unwrap_or_else(|| {
            panic!("state {s} matches no read the PLC answered after read {i}: {:?}", &reads[i..reads.len().min(i + 5)])
        });
        i += j + 1;
    }
}

#[test]
fn the_stack_tracks_the_paper_sine_through_omron_fins_on_loopback() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let port = free_udp_port();
    let cfg_path = fins_config(dir.path(), "finssine", port, 4.0);
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let sim = Sim::start(&cfg_path, port, &dir.path().join("sim.log"));
    let pfx = prefix("hwf");
    let out = dir.path().join("run");
    let mut cmd = finstack(&["run", "--quiet", "--plant", "hardware", "--ipc-prefix", &pfx, "--config"]);
    cmd.arg(&cfg_path).arg("--out").arg(&out);
    let printed = String::from_utf8(run_ok(&mut cmd).stdout).unwrap();
    // What finstack left in the PLC, read by the independent client: the fin's two DA words and
    // the DA unit's conversion enable word, and the simulator's own last write.
    let c = &cfg.hardware.omron_fins;
    let (first_output, enable_word) = (c.valve_outputs[0].min(c.valve_outputs[1]), unit_word(c.da_unit, 0));
    let left = fins_client(
        port,
        c,
        &[format!("read:{}:2", unit_word(c.da_unit, first_output)), format!("read:{enable_word}:1")],
    );
    let events = sim.stop();
    assert_eq!(shm_left(&pfx), Vec::<String>::new());

    let last_write = events
        .iter()
        .rev()
        .find_map(|e| if let Event::Write { lower, upper, .. } = e { Some((*lower, *upper)) } else { None })
        .unwrap();
    let reads = client_reads(&left);
    // valve_outputs = [4, 3]: word order is upper, lower.
    assert_eq!((reads[0][1], reads[0][0]), last_write, "the client reads the words the PLC last got");
    assert_eq!(last_write, (0, 0), "0 V written when the driver stopped");
    let bits = 1 << (c.valve_outputs[0] - 1) | 1 << (c.valve_outputs[1] - 1);
    assert_eq!(reads[1][0] & bits, bits, "the two outputs' conversion enable bits are set: {left}");

    let s = RunSummary::read(&out.join("summary.json")).unwrap();
    let t = &s.tracking;
    let hw = s.hardware.as_ref().expect("a hardware section");
    assert!(t.rms_error_after_1s_mm < 5.0, "rms |r| = {} mm", t.rms_error_after_1s_mm);
    if hw.outages.is_empty() {
        assert!(t.max_abs_error_after_1s_mm < WIDE_ERROR_MM, "max |r| = {} mm", t.max_abs_error_after_1s_mm);
    }
    let cycles = cfg.loop_.cycles();
    assert!(
        hw.counters.states * 3 >= cycles * 2,
        "{} states for {cycles} cycles: {:?}",
        hw.counters.states,
        hw.counters
    );
    assert!(hw.outages.iter().all(|o| o.restored_ns.is_some()), "{hw:?}");
    assert_eq!(hw.counters.rejected_non_finite + hw.counters.rejected_out_of_range, 0);
    assert!(hw.zeroed_on_exit);
    // The FINS round trips, reads and writes apart (reported, not judged).
    let lat = s.latency_ns.as_ref().unwrap();
    let (read, write) = (&lat["device_read"], &lat["device_write"]);
    assert!(read.count >= hw.counters.states && write.count > 0, "{read:?} {write:?}");
    assert!(printed.contains("omron-fins"), "{printed}");
    let a = hw.loop_allocations.expect("fin-hw counts its loop's allocations");
    assert_eq!(a.rt_system_allocations, hw.counters.ipc_allocations, "{a:?} {:?}", hw.counters);
    assert_eq!(a.rt_system_frees, hw.counters.ipc_frees);
    let messages = mcap_messages(&out.join("recording.mcap"));
    check_device_consistency(&cfg, &messages, &events);
}

#[test]
fn an_independent_fins_client_and_finstack_agree_on_the_plc_memory() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let port = free_udp_port();
    let cfg_path = fins_config(dir.path(), "finsclient", port, 2.0);
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let c = cfg.hardware.omron_fins.clone();
    let sim = Sim::start(&cfg_path, port, &dir.path().join("sim.log"));
    let mut device = finstack::stack::device::open(&cfg);
    device.connect().unwrap();
    assert_eq!(device.health(), Health::Up);
    let (lower_word, upper_word) = (unit_word(c.da_unit, c.valve_outputs[0]), unit_word(c.da_unit, c.valve_outputs[1]));
    let position_word = unit_word(c.ad_unit, c.position_input);
    let da = AnalogScale::new(c.da_range, c.da_resolution);
    assert_eq!(c.da_range, AnalogRange::ZeroTo10V);

    // finstack writes, the client reads: 4 V on the lower chamber's output at 1/4000 over 0-10 V.
    device.write_valves(&[[4.0, 0.0]]).unwrap();
    let got = fins_client(
        port,
        &c,
        &[
            format!("read:{lower_word}:1"),
            format!("read:{upper_word}:1"),
            format!("read:{}:1", unit_word(c.da_unit, 0)),
        ],
    );
    let r = client_reads(&got);
    assert_eq!((r[0][0], r[1][0]), (1600, 0), "{got}");
    assert_eq!(r[2][0] & 0b1100, 0b1100, "outputs 3 and 4 enabled: {got}");

    // The client writes (2.5 V on the upper chamber's output), the model bends the fin, finstack
    // and the client read the same position word.
    let upper_counts = i64::from(da.counts(2.5) as i16);
    let first = lower_word.min(upper_word);
    let pair = if lower_word < upper_word { format!("0,{upper_counts}") } else { format!("{upper_counts},0") };
    let wrote = fins_client(port, &c, &[format!("write:{first}:{pair}")]);
    assert_eq!(wrote["writes"][0][1], "0000", "{wrote}");
    let mut positions = [Position::default()];
    device.read_positions(&mut positions).unwrap();
    let ours = positions[0];
    let theirs = client_reads(&fins_client(port, &c, &[format!("read:{position_word}:1")]))[0][0];
    assert!((i64::from(ours.raw) - theirs).abs() <= ROUNDING_COUNTS, "finstack read {}, the client {theirs}", ours.raw);
    // The model's z for u = lower − upper = −2.5 V (paper-sine's functions are constant in time),
    // to within one count of the AD input.
    let z = finstack::FinModel::new(&cfg.plant.params()).z_mm(-2.5, 0.0);
    let mm_per_count = c.position_mm_per_volt / AnalogScale::new(c.ad_range, c.ad_resolution).counts_per_volt;
    assert!((ours.y_mm - z).abs() <= mm_per_count, "y = {} mm, the model's z = {z} mm", ours.y_mm);
    device.write_valves(&[[0.0, 0.0]]).unwrap();
    let events = sim.stop();
    let writes: Vec<(i64, i64)> = events
        .iter()
        .filter_map(|e| if let Event::Write { lower, upper, .. } = e { Some((*lower, *upper)) } else { None })
        .collect();
    assert_eq!(writes, vec![(1600, 0), (0, upper_counts), (0, 0)], "the simulator's own account");
}

#[test]
fn a_bad_omron_fins_config_or_an_unreachable_plc_stops_the_run() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let bad = write_cfg(
        dir.path(),
        "finsbad",
        "[hardware]\nbackend = \"omron-fins\"\n[hardware.omron_fins]\nlocal_port = 70000\npc_network = 200\npc_node = 0\n\
         plc_network = 128\nplc_node = 255\nda_unit = 96\nvalve_outputs = [1, 3]\nda_range = \"0-5V\"\n\
         da_resolution = 12000\nad_unit = 96\nposition_input = 9\nad_resolution = 0\nposition_mm_per_volt = 0.0\n\
         position_offset_mm = nan\n",
    );
    let check = finstack(&["check", "--config"]).arg(&bad).output().unwrap();
    let stderr = String::from_utf8_lossy(&check.stderr);
    assert_eq!(check.status.code(), Some(2), "{stderr}");
    for field in [
        "hardware.omron_fins.local_port = 70000",
        "hardware.omron_fins.pc_network = 200",
        "hardware.omron_fins.pc_node = 0",
        "hardware.omron_fins.plc_network = 128",
        "hardware.omron_fins.plc_node = 255",
        "hardware.omron_fins.da_unit = 96",
        "hardware.omron_fins.ad_unit = 96",
        "hardware.omron_fins.valve_outputs = [1, 3]",
        "hardware.omron_fins.da_range = \"0-5V\"",
        "hardware.omron_fins.da_resolution = 12000",
        "hardware.omron_fins.position_input = 9",
        "hardware.omron_fins.ad_resolution = 0",
        "hardware.omron_fins.position_mm_per_volt = 0",
        "hardware.omron_fins.position_offset_mm = NaN",
    ] {
        assert!(stderr.contains(field), "{field} is named: {stderr}");
    }
    let same = write_cfg(dir.path(), "finssame", "[hardware.omron_fins]\npc_node = 1\nplc_node = 1\nad_unit = 0\n");
    let check = finstack(&["check", "--config"]).arg(&same).output().unwrap();
    let stderr = String::from_utf8_lossy(&check.stderr);
    assert_eq!(check.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("hardware.omron_fins.pc_node = 1") && stderr.contains("hardware.omron_fins.ad_unit = 0"),
        "{stderr}"
    );
    for (name, text, word) in [
        ("finsunknown", "[hardware.omron_fins]\nbaud = 9600\n", "baud"),
        ("finsrange", "[hardware.omron_fins]\nad_range = \"0-20mA\"\n", "0-20mA"),
    ] {
        let cfg = write_cfg(dir.path(), name, text);
        let check = finstack(&["check", "--config"]).arg(&cfg).output().unwrap();
        let stderr = String::from_utf8_lossy(&check.stderr);
        assert_eq!(check.status.code(), Some(2), "{stderr}");
        assert!(stderr.contains(word), "{stderr}");
    }
    let many = write_cfg(dir.path(), "finsmany", "[fins]\ncount = 2\n[hardware]\nbackend = \"omron-fins\"\n");
    let check = finstack(&["check", "--config"]).arg(&many).output().unwrap();
    let stderr = String::from_utf8_lossy(&check.stderr);
    assert_eq!(check.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("hardware.backend = \"omron-fins\"") && stderr.contains("fins.count = 2"), "{stderr}");
    let run = finstack(&["run", "--plant", "hardware", "--config"]).arg(&bad).output().unwrap();
    assert_eq!(run.status.code(), Some(2), "{}", String::from_utf8_lossy(&run.stderr));

    // Nothing listens on the port: the probe's first request is refused (ICMP port unreachable).
    let port = free_udp_port();
    let cfg_path = fins_config(dir.path(), "finsnone", port, 2.0);
    let out = dir.path().join("run");
    let run = finstack(&["run", "--quiet", "--plant", "hardware", "--ipc-prefix", &prefix("hwfn"), "--config"])
        .arg(&cfg_path)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(&format!("omron-fins 127.0.0.1:{port}")) && stderr.contains("unreachable"), "{stderr}");
    assert!(!out.join("recording.mcap").exists(), "nothing started");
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
fn the_driver_loop_with_omron_fins_never_calls_the_system_allocator_even_through_an_outage() {
    let _g = serial();
    let (_, allocs, frees) = counted(|| drop(std::hint::black_box(vec![0u8; 4096])));
    assert_eq!((allocs, frees), (1, 1), "the counters see the RT thread");

    let dir = tempfile::tempdir().unwrap();
    let port = free_udp_port();
    let cfg_path = fins_config(dir.path(), "finsalloc", port, 60.0);
    let mut cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    cfg.ipc.prefix = prefix("hwfa");
    let sim = Sim::start(&cfg_path, port, &dir.path().join("sim.log"));
    let ipc = finstack::wire::ipc::Ipc::open(&cfg.ipc.prefix, "hw-fins-alloc-test", cfg.fin.id).unwrap();
    let valves = ipc.publisher::<ValveSample>().unwrap();
    let states = ipc.subscriber::<StateSample>(64).unwrap();
    let map = cfg.hardware.device_of(&cfg.fin_ids(), cfg.fin.id).unwrap();
    let mut device = finstack::stack::device::open_map(&cfg, &map);
    assert_eq!(device.fins(), 1, "one fin per FINS device");
    finstack::stack::hardware::bring_up(device.as_mut()).unwrap();
    let mut driver = finstack::stack::hardware::HardwareDriver::new(&cfg, &ipc, device, &map.fins).unwrap();
    let period_ns = cfg.loop_.period_ns();
    let mut k = 0u64;
    let mut received = 0usize;
    let mut step = |driver: &mut finstack::stack::hardware::HardwareDriver| {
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
    let events = sim.events();
    let _ = sim.stop();
    assert_eq!(total, (0, 0), "system-allocator calls and frees in the driver's loop; {c:?}");
    assert!(c.outages >= 1 && c.reconnects == c.outages, "the silence broke the link, which was mended: {c:?}");
    assert!(c.timed_out_reads > 0 && c.reads_while_down > 0, "{c:?}");
    assert!(received as u64 >= c.states.saturating_sub(1) && c.states > 200, "states: {received} received, {c:?}");
    assert!(events.contains(&Event::Silent) && events.contains(&Event::Back));
    drop(driver);
    drop((valves, states, ipc));
    let _ = finstack::wire::ipc::remove_unused_domain(&cfg.ipc.prefix);
}
