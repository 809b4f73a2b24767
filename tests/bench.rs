//! `finstack bench` produces well-formed evidence (issue: jitter benchmarking). A short run
//! (2 s phases, one pair) is checked for structure only: every `.hgrm` parses, histogram
//! counts match rate × duration within 1 %, `bench.json` has every section, stress-ng is gone
//! afterwards, and a machine without stress-ng/cyclictest gets a clear message instead of a
//! failure; the IPC ping-pong times exactly the round trips asked for in every placement, and
//! `--ipc-samples 0` skips it. No latency value is judged here: that is what the bench reports.

use std::path::Path;
use std::process::Command;
use std::sync::Mutex;

use finstack::ops::bench::{BenchReport, Load};
use finstack::ops::ipc_bench::{self, Placement};
use finstack::rt::latency::parse_hgrm;

static SERIAL: Mutex<()> = Mutex::new(());

/// `--ipc-samples`: hops timed per IPC transport.
const IPC_SAMPLES: u64 = 300;

fn bench(
    out: &Path,
    prefix: &str,
    load: &str,
    ipc_samples: u64,
    path_env: Option<&str>,
) -> (BenchReport, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_finstack"));
    cmd.args([
        "bench",
        "--quiet",
        "--duration",
        "2",
        "--pairs",
        "1",
        "--ipc-samples",
        &ipc_samples.to_string(),
        "--load",
        load,
    ])
    .args(["--ipc-prefix", prefix, "--out"])
    .arg(out);
    if let Some(p) = path_env {
        cmd.env("PATH", p);
    }
    let res = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr).into_owned();
    assert!(res.status.success(), "bench failed: {stderr}");
    let report: BenchReport = serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    (report, stderr, String::from_utf8_lossy(&res.stdout).into_owned())
}

fn stress_ng_running() -> bool {
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .any(|e| std::fs::read_to_string(e.path().join("comm")).is_ok_and(|c| c.trim_end().starts_with("stress-ng")))
}

/// All `.hgrm` files under `dir`, recursively.
fn hgrms(dir: &Path, found: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            hgrms(&p, found);
        } else if p.extension().is_some_and(|x| x == "hgrm") {
            found.push(p);
        }
    }
}

#[test]
fn a_short_bench_under_cpu_load_yields_well_formed_outputs() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let (r, _, stdout) = bench(&out, &format!("fb{}a_", std::process::id()), "cpu", IPC_SAMPLES, None);
    assert!(!stress_ng_running(), "stress-ng must be stopped after the bench");

    // counts: 100 Hz × 2 s = 200 releases (201, k = 0..=200) within 1 %: every release is
    // either measured or counted as skipped (a host stall skips releases, it never hides them)
    let expected = r.rate_hz * r.phase_duration_s;
    for phase in r.phases.iter().filter(|p| p.kind != "cyclictest") {
        for (measure, f) in &phase.measures {
            if measure == "hop" || measure.ends_with("_co") {
                continue; // hop pairs valve and telemetry samples; *_co adds synthetic values
            }
            let c = (f.latency.count + phase.skipped_periods) as f64;
            let what = format!("{} {measure}", phase.kind);
            assert!((c - expected).abs() <= 0.01 * expected + 1.0, "{what}: {c} values + skips, expected ≈ {expected}");
        }
    }
    for measure in ["wake", "compute", "response", "actuation", "state_age"] {
        assert!(r.table.contains_key(measure), "table lacks {measure}: {:?}", r.table.keys());
    }
    assert!(r.table["wake"].contains_key("baseline") && r.table["wake"].contains_key("stack"));
    // baseline, cyclictest in a phase of its own (when installed), stack
    let kinds: Vec<&str> = r.phases.iter().map(|p| p.kind.as_str()).collect();
    let want: &[&str] =
        if r.tools.cyclictest_available { &["baseline", "cyclictest", "stack"] } else { &["baseline", "stack"] };
    assert_eq!(kinds, want);
    assert_eq!(r.ratios.len(), 1);
    // the headline: the stack's own misses per million, every miss attributed
    let stack = r.phases.iter().find(|p| p.kind == "stack").unwrap();
    let h = r.headline.expect("bench.json has a headline");
    let by = stack.by_cause.expect("a stack phase attributes its misses");
    assert_eq!((h.stack_misses, h.platform_misses), (by.stack, by.platform));
    // the merged table carries the causes of the stack's misses (the phase's, summed)
    let resp = r.table["response"]["stack"].by_cause.expect("table.response.stack.by_cause");
    let act = r.table["actuation"]["stack"].by_cause.expect("table.actuation.stack.by_cause");
    assert_eq!(resp.total() + act.total(), by.total());
    // the stack's cycles: every release ran, or was skipped (the load may stall the host)
    let c = (h.cycles + stack.skipped_periods) as f64;
    assert!((c - expected).abs() <= 0.01 * expected + 1.0, "{c} cycles + skips, expected ≈ {expected}: {h:?}");
    assert!(r.ratios[0].wake_p50 > 0.0);
    assert_eq!(r.ipc.len(), 4, "{:?}", r.ipc);
    for h in &r.ipc {
        // one value per timed hop: exactly what --ipc-samples asked for
        assert_eq!(h.latency_ns.count, IPC_SAMPLES, "{}", h.transport);
    }
    // the ping-pong: every placement, one value per timed round trip, in the table too
    let placements: Vec<&str> = r.ipc_ping_pong.iter().map(|p| p.placement.as_str()).collect();
    assert_eq!(placements, Placement::ALL.map(Placement::name), "{:?}", r.ipc_ping_pong);
    for p in &r.ipc_ping_pong {
        assert_eq!((p.round_trips, p.hop_ns.count), (IPC_SAMPLES, IPC_SAMPLES), "{}", p.placement);
        assert!(stdout.contains(&format!("  {:<15} n={IPC_SAMPLES}", p.placement)), "{stdout}");
    }
    assert!(r.tools.stress_ng.contains("--cpu 2"), "{}", r.tools.stress_ng);
    assert!(r.scheduling.contains_key("baseline") && r.scheduling.contains_key("fin-controller"));
    assert!(!r.host.kernel_release.is_empty());

    // the percentile plot exists as SVG (with its labels as text) and as a decodable PNG
    let svg = std::fs::read_to_string(out.join("bench-percentiles.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("</svg>") && svg.contains("deadline"), "SVG lacks labels");
    // the load is named as on the command line, in the plot title and the printed table
    assert!(svg.contains("load cpu:"), "plot title names the load as `cpu`");
    assert!(stdout.contains("load cpu ("), "{stdout}");
    for (load, name) in [(Load::None, "none"), (Load::Cpu, "cpu"), (Load::Mixed, "mixed")] {
        assert_eq!(load.to_string(), name);
    }
    let png = std::fs::File::open(out.join("bench-percentiles.png")).unwrap();
    let info = png::Decoder::new(std::io::BufReader::new(png)).read_info().unwrap().info().clone();
    assert!(info.width >= 600 && info.height >= 400, "{}×{}", info.width, info.height);

    // one interval log (1 s intervals) per measure and phase, read by PyPI hdrhistogram's
    // HistogramLogReader: it holds every value of the phase (the stack's, less what the
    // recording lost), in about one interval per second
    let base = r.phases.iter().find(|p| p.kind == "baseline").unwrap();
    let stack = r.phases.iter().find(|p| p.kind == "stack").unwrap();
    let sdir = Path::new(&stack.dir);
    let mut logs = vec![Path::new(&base.dir).join("wake.hlog")];
    let measures = ["wake", "compute", "response", "actuation", "state_age"];
    logs.extend(measures.iter().map(|m| sdir.join(format!("{m}.hlog"))));
    let read = crate::common::run_python(crate::common::PY_HLOG, &logs.iter().map(|p| p.as_path()).collect::<Vec<_>>());
    let lost = |topic: &str| -> u64 {
        let s = finstack::RunSummary::read(&sdir.join("summary.json")).unwrap();
        s.faults.expect("a run has a faults section").lost_samples.get(topic).copied().unwrap_or(0)
    };
    let max_intervals = r.phase_duration_s.ceil() as u64 + 2;
    for (i, log) in logs.iter().enumerate() {
        let got = &read[log.to_str().unwrap()];
        let (phase, measure, lost) = if i == 0 {
            (base, "wake", 0)
        } else {
            (stack, measures[i - 1], lost(if i == 4 { "valve" } else { "telemetry" }))
        };
        let want = &phase.measures[measure].latency;
        let what = format!("{}: {got}", log.display());
        assert_eq!(got["count"].as_u64().unwrap() + lost, want.count, "{what}");
        let n = got["intervals"].as_u64().unwrap();
        assert!(n >= r.phase_duration_s as u64 && n <= max_intervals, "{what}");
        assert!(got["start_time"].as_f64().unwrap() > 1.6e9, "StartTime is a UNIX time: {what}");
        if i == 0 {
            assert_eq!(got["max"].as_u64().unwrap(), want.max, "{what}");
        }
    }

    // every .hgrm parses and agrees with its count
    let mut files = Vec::new();
    hgrms(&out, &mut files);
    assert!(files.len() >= 10, "{files:?}");
    for f in files {
        let h = parse_hgrm(&std::fs::read_to_string(&f).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert!(h.total_count > 0, "{}", f.display());
        assert_eq!(h.rows.last().unwrap().total_count, h.total_count, "{}", f.display());
    }
}

#[test]
fn a_valve_placement_comparison_runs_both_placements_in_alternating_pairs() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let pfx = format!("fb{}v_", std::process::id());
    let res = Command::new(env!("CARGO_BIN_EXE_finstack"))
        .args(["bench", "--quiet", "--duration", "1", "--pairs", "2", "--ipc-samples", "0"])
        .args(["--compare", "valve-placement", "--ipc-prefix", &pfx, "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let r: BenchReport = serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    assert_eq!(r.compare.as_deref(), Some("valve-placement"));
    let kinds: Vec<(u32, &str)> = r.phases.iter().map(|p| (p.pair, p.kind.as_str())).collect();
    let (io, same) = ("stack-valve-io-core", "stack-valve-same-core");
    assert_eq!(kinds, [(1, io), (1, same), (2, same), (2, io)], "A/B, then B/A");
    let cfg = finstack::Config::default();
    for p in &r.phases {
        let s = finstack::RunSummary::read(&Path::new(&p.dir).join("summary.json")).unwrap();
        let valve_core = s.platform.unwrap().processes["fin-valve"].core;
        let want = if p.kind == same { cfg.rt.controller_core } else { cfg.rt.io_core };
        assert_eq!(valve_core, Some(want), "{}: the valve driver's core", p.kind);
    }
    assert!(r.table["actuation"].contains_key(io) && r.table["actuation"].contains_key(same));
}

#[test]
fn a_machine_without_stress_ng_or_cyclictest_is_told_so() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let (r, stderr, stdout) = bench(&out, &format!("fb{}b_", std::process::id()), "mixed", 0, Some("/nonexistent"));
    assert!(stderr.contains("stress-ng is not installed"), "{stderr}");
    assert!(stderr.contains("cyclictest is not installed"), "{stderr}");
    assert!(r.tools.stress_ng.contains("not installed"));
    assert!(!r.tools.cyclictest_available);
    assert!(r.table["wake"].contains_key("baseline"));
    // --ipc-samples 0 skips the IPC hop comparison and the ping-pong
    assert!(r.ipc.is_empty() && r.ipc_ping_pong.is_empty(), "{:?} {:?}", r.ipc, r.ipc_ping_pong);
    assert!(!stdout.contains("IPC hop") && !stdout.contains("IPC ping-pong"), "{stdout}");
    assert!(!out.join("ipc").exists());
}

#[test]
fn the_ping_pong_times_each_asked_round_trip_in_every_placement() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    const ROUND_TRIPS: u64 = 20;
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = finstack::Config::default();
    cfg.ipc.prefix = format!("fb{}c_", std::process::id());
    let config_path = dir.path().join("config.toml");
    std::fs::write(&config_path, cfg.to_toml_string()).unwrap();
    let out = dir.path().join("ipc");
    let exe = Path::new(env!("CARGO_BIN_EXE_finstack"));
    let results = ipc_bench::ping_pong(&cfg, &config_path, exe, ROUND_TRIPS, &out).unwrap();
    let _ = finstack::wire::ipc::clean_up_domain(&cfg.ipc.prefix);

    let placements: Vec<&str> = results.iter().map(|p| p.placement.as_str()).collect();
    assert_eq!(placements, Placement::ALL.map(Placement::name));
    for (p, placement) in results.iter().zip(Placement::ALL) {
        let what = format!("{p:?}");
        // exactly the asked round trips are timed; the warm-up is run and not recorded
        assert_eq!(p.round_trips, ROUND_TRIPS, "{what}");
        assert_eq!(p.hop_ns.count, ROUND_TRIPS, "{what}");
        assert_eq!(p.warmup_round_trips, ipc_bench::PING_PONG_WARMUP, "{what}");
        let h = p.hop_ns;
        assert!(h.min > 0 && h.min <= h.p50 && h.p50 <= h.p99 && h.p99 <= h.max, "{what}");
        // both sides spin, so both must run SCHED_OTHER, on the placement's cores
        assert_eq!(p.policy, "SCHED_OTHER", "{what}");
        let (pinger, ponger) = placement.cores(&cfg);
        assert_eq!((p.pinger_core, p.ponger_core), (Some(pinger), Some(ponger)), "{what}");
        // the histogram file holds the same values
        let hgrm = out.join(format!("ping-pong-{}.hgrm", p.placement));
        let parsed = parse_hgrm(&std::fs::read_to_string(&hgrm).unwrap()).unwrap();
        assert_eq!(parsed.total_count, ROUND_TRIPS, "{}", hgrm.display());
    }
    let same = &results[0];
    let cross = &results[2];
    assert_eq!(same.pinger_core, same.ponger_core);
    assert_ne!(cross.pinger_core, cross.ponger_core);
}

#[test]
fn the_fins_bench_runs_both_layouts_of_each_fin_count_and_draws_the_growth() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let pfx = format!("fb{}f_", std::process::id());
    let (fins, rate, duration) = ([1u32, 3], 200.0, 1.0);
    let list = fins.map(|n| n.to_string()).join(",");
    let res = Command::new(env!("CARGO_BIN_EXE_finstack"))
        .args(["bench", "--quiet", "--pairs", "2", "--ipc-samples", "0", "--baseline-duration", "0.5"])
        .args(["--fins", &list, "--rate", &rate.to_string(), "--duration", &duration.to_string()])
        .args(["--ipc-prefix", &pfx, "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let r: BenchReport = serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    // per pair: the baseline, then each fin count in both layouts, alternating which goes first
    let stacks: Vec<(u32, &str)> =
        r.phases.iter().filter(|p| p.kind.starts_with("fins-")).map(|p| (p.pair, p.kind.as_str())).collect();
    assert_eq!(
        stacks,
        [
            (1, "fins-1"),
            (1, "fins-1-per-fin"),
            (1, "fins-3"),
            (1, "fins-3-per-fin"),
            (2, "fins-1-per-fin"),
            (2, "fins-1"),
            (2, "fins-3-per-fin"),
            (2, "fins-3")
        ]
    );
    assert!(r.phases.iter().filter(|p| p.kind == "baseline").count() == 2);
    // one row per fin count and layout, in fin order
    let rows: Vec<(u32, &str)> = r.fins_growth.iter().map(|g| (g.fins, g.layout.as_str())).collect();
    assert_eq!(rows, [(1, "one-controller"), (1, "per-fin"), (3, "one-controller"), (3, "per-fin")]);
    let cycles = (rate * duration) as u64 + 1;
    for g in &r.fins_growth {
        // one controller: a response per cycle; per fin: one per fin and cycle (both pairs)
        let per_cycle = if g.layout == "per-fin" { u64::from(g.fins) } else { 1 };
        let want = 2 * cycles * per_cycle;
        let got = g.response.count;
        // a release the host took the vCPU through is skipped, never replayed (and counted, per
        // fin in the per-fin layout): those cycles have no response
        let skipped: u64 = r.phases.iter().filter(|p| p.kind == g.kind).map(|p| p.skipped_periods).sum();
        assert!(
            got <= want && (want - got) <= skipped + want / 100,
            "{}: {got} responses, {want} expected less the {skipped} skipped periods",
            g.kind
        );
        assert!(g.compute_per_fin_p50_ns > 0.0, "{}", g.kind);
        // the growth per added fin is against the fewest fins of the same layout
        let fewest = r.fins_growth.iter().find(|f| f.layout == g.layout).unwrap();
        match g.compute_added_per_fin_p50_ns {
            None => assert_eq!(g.fins, fewest.fins, "{}", g.kind),
            Some(ns) => {
                let want = (g.compute.p50 as f64 - fewest.compute.p50 as f64) / f64::from(g.fins - fewest.fins);
                assert!((ns - want).abs() < 1e-6, "{}: {ns} ns per added fin, {want} from the rows", g.kind);
            }
        }
        // every process's CPU is measured; it is read in clock ticks (10 ms), so a process that
        // used less than a tick in a 1 s phase reads 0 (seen: fin-plant of fins-1-per-fin), but
        // the stack as a whole did run
        for p in ["fin-controller", "fin-valve", "fin-plant", "fin-logger"] {
            assert!(
                g.cpu_ms_per_s.get(p).is_some_and(|ms| ms.is_finite() && *ms >= 0.0),
                "{}: CPU of {p}: {:?}",
                g.kind,
                g.cpu_ms_per_s
            );
        }
        assert!(g.cpu_ms_per_s.values().sum::<f64>() > 0.0, "{}: {:?}", g.kind, g.cpu_ms_per_s);
    }
    // the per-fin layout ran a controller per fin, each in its own directory
    let per_fin = r.phases.iter().find(|p| p.kind == "fins-3-per-fin").unwrap();
    for id in 0..3 {
        assert!(Path::new(&per_fin.dir).join(format!("fins/{id}/controller.json")).is_file());
    }
    let svg = std::fs::read_to_string(out.join("fins-growth.svg")).unwrap();
    assert!(svg.contains("response p99, one controller for all fins") && svg.contains("a process set per fin"));
}

#[test]
fn the_pinning_and_sentinel_offset_comparisons_run_each_variant_as_named() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    for (compare, b) in [("pinning", "stack-launcher-unpinned"), ("sentinel-offset", "stack-sentinel-aligned")] {
        let out = dir.path().join(compare);
        let pfx = format!("fb{}{}_", std::process::id(), &compare[..3]);
        let res = Command::new(env!("CARGO_BIN_EXE_finstack"))
            .args(["bench", "--quiet", "--duration", "1", "--pairs", "1", "--ipc-samples", "0"])
            .args(["--compare", compare, "--ipc-prefix", &pfx, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(res.status.success(), "{compare}: {}", String::from_utf8_lossy(&res.stderr));
        let r: BenchReport = serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
        assert_eq!(r.compare.as_deref(), Some(compare));
        let kinds: Vec<&str> = r.phases.iter().map(|p| p.kind.as_str()).collect();
        assert_eq!(kinds, ["stack", b], "{compare}: A then B");
        for p in &r.phases {
            let cfg = finstack::Config::load(Some(&Path::new(&p.dir).join("config.toml"))).unwrap();
            assert_eq!(cfg.sentinel.offset, p.kind != "stack-sentinel-aligned", "{}: [sentinel] offset", p.kind);
        }
        assert!(r.table["response"].contains_key("stack") && r.table["response"].contains_key(b));
    }
}

#[test]
fn a_traced_baseline_names_the_task_that_held_its_core_off() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = dir.path().join("trace.toml");
    std::fs::write(&cfg_path, "[loop]\nperiod_s = 0.001\n[trace]\nenabled = true\n").unwrap();
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let out = dir.path().join("bench");
    let pfx = format!("fb{}t_", std::process::id());
    let mut bench = Command::new(env!("CARGO_BIN_EXE_finstack"))
        .args(["bench", "--quiet", "--duration", "1", "--baseline-duration", "4", "--pairs", "1"])
        .args(["--ipc-samples", "0", "--ipc-prefix", &pfx, "--config"])
        .arg(&cfg_path)
        .arg("--out")
        .arg(&out)
        .spawn()
        .unwrap();
    // the baseline phase comes first: once its folder is there, hold the controller's core
    // with a 30 ms SCHED_FIFO 99 spinner (at the sentinels' priority, above the loop's 80)
    let phase = out.join("pair-1-baseline");
    let t = std::time::Instant::now();
    while !phase.exists() && t.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let core = cfg.rt.controller_core.to_string();
    // `timeout` itself stays SCHED_OTHER and unpinned, so that it can stop the spinner
    let hog = Command::new("timeout")
        .args(["0.03", "chrt", "-f", "99", "taskset", "-c", &core, "sh", "-c", "while :; do :; done"])
        .status()
        .unwrap();
    assert_eq!(hog.code(), Some(124), "the spinner ran until its time-out");
    assert!(bench.wait().unwrap().success());
    let r: BenchReport = serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    let base = r.phases.iter().find(|p| p.kind == "baseline").expect("a baseline phase");
    let tracer: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(phase.join("tracer.json")).unwrap()).unwrap();
    assert_eq!(tracer["available"], true, "this machine traces (root, tracefs): {tracer}");
    assert_eq!(tracer["misses_seen"].as_u64(), Some(base.miss_events.len() as u64), "{tracer}");
    assert_eq!(tracer["misses_written"], tracer["misses_seen"]);
    // every late wake-up has its miss file and verdict; the spinner's are named
    for e in &base.miss_events {
        let text = std::fs::read_to_string(phase.join("misses").join(format!("k{}.txt", e.k))).unwrap();
        assert_eq!(e.verdict.as_deref(), text.lines().find_map(|l| l.strip_prefix("verdict: ")), "k{}", e.k);
        assert!(text.contains(" of fin-baseline on core "), "{text}");
    }
    // one process: chrt, which runs taskset, which runs sh (the trace names it as it was
    // when last switched in)
    let spinner = |by: &str| ["chrt (", "taskset (", "sh ("].iter().any(|n| by.starts_with(n));
    let by_spinner: Vec<_> = base.miss_events.iter().filter(|e| e.by.as_deref().is_some_and(spinner)).collect();
    assert!(!by_spinner.is_empty(), "the spinner's misses are named: {:?}", base.miss_events);
    for e in by_spinner {
        assert_eq!(e.detail(), "platform/preempted", "{e:?}");
    }
}
