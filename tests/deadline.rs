//! The deadline proof with ground truth: misses whose cause is known in advance, and their
//! attribution ([`finstack::data::attribution`]) by the controller's own clocks, the
//! sentinels and the kernel trace (`--trace`, root and tracefs).
//!
//! - `hog:core<N>…:fifo90` takes the controller's core with a SCHED_FIFO spinner between
//!   the controller (80) and the sentinel (99): the platform's, preempted, by `hog-core<N>`;
//! - `hog:core<N>` at the sentinels' priority: the platform's;
//! - `stall:controller…:sleep` makes the controller sleep inside one cycle: the stack's, blocked;
//! - `stall:controller` makes it burn inside one cycle: the stack's, compute.
//!
//! Each test asserts causes, counts and files, never a latency. Each classifier was broken by
//! hand once (see the README's "Deadline proof") to see these fail.

use std::path::Path;

use finstack::{Config, RunSummary};

use crate::common::*;

/// A freerun sine at 100 Hz for `duration_s`.
fn freerun_cfg(dir: &Path, name: &str, duration_s: f64) -> (std::path::PathBuf, Config) {
    let path = write_cfg(dir, name, &format!("[loop]\nduration_s = {duration_s}\n[plant]\nmode = \"freerun\"\n"));
    let cfg = Config::load(Some(&path)).unwrap();
    (path, cfg)
}

fn run(cfg: &Path, out: &Path, pfx: &str, faults: &[&str]) -> RunSummary {
    run_with(cfg, out, pfx, faults, &[])
}

/// [`run`] with `--trace`.
fn run_traced(cfg: &Path, out: &Path, pfx: &str, faults: &[&str]) -> RunSummary {
    run_with(cfg, out, pfx, faults, &["--trace"])
}

fn run_with(cfg: &Path, out: &Path, pfx: &str, faults: &[&str], extra: &[&str]) -> RunSummary {
    let mut cmd = finstack(&["run", "--quiet", "--no-report", "--ipc-prefix", pfx]);
    cmd.args(extra).arg("--config").arg(cfg).arg("--out").arg(out);
    for f in faults {
        cmd.args(["--fault", f]);
    }
    run_ok(&mut cmd);
    RunSummary::read(&out.join("summary.json")).unwrap()
}

/// The attributed misses and skips inside fault `i`'s window: `(detail, count)` each, and
/// the preemptors the trace named.
fn in_window(summary: &RunSummary, i: usize) -> (Vec<(String, u64)>, Vec<String>) {
    let r = &summary.faults.as_ref().expect("a faults section").injected[i];
    (r.details.iter().map(|(d, n)| (d.clone(), *n)).collect(), r.by.clone())
}

#[test]
fn each_known_cause_is_attributed_as_it_was_caused() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (cfg_path, cfg) = freerun_cfg(dir.path(), "groundtruth", 6.5);
    let out = dir.path().join("run");
    let core = cfg.rt.controller_core;
    let faults = [
        format!("hog:core{core}@1.5+40ms:fifo90"),
        "stall:controller@2.5+40ms:sleep".to_string(),
        "stall:controller@3.5+40ms".to_string(),
        format!("hog:core{core}@4.5+60ms"),
    ];
    let refs: Vec<&str> = faults.iter().map(String::as_str).collect();
    let summary = run_traced(&cfg_path, &out, &prefix("gt"), &refs);
    let tracer = json(&out.join("tracer.json"));
    assert_eq!(tracer["available"], true, "this machine traces (root, tracefs): {tracer}");
    let hog_name = format!("hog-core{core}");
    let expected = [
        ("platform/preempted", Some(hog_name.as_str())),
        ("stack/blocked", None),
        ("stack/compute", None),
        ("platform/preempted", Some(hog_name.as_str())),
    ];
    for (i, (detail, by)) in expected.iter().enumerate() {
        let (seen, who) = in_window(&summary, i);
        assert!(!seen.is_empty(), "{}: the fault caused a miss", faults[i]);
        for (d, _) in &seen {
            assert_eq!(d, detail, "{}: every miss in its window: {seen:?}", faults[i]);
        }
        if let Some(name) = by {
            assert!(
                !who.is_empty() && who.iter().all(|w| w.starts_with(name)),
                "{}: the preemptor is named: {who:?}",
                faults[i]
            );
        }
    }
    // one miss file per miss the tracer saw, each with a verdict line
    let d = summary.deadline.as_ref().unwrap();
    assert_eq!(tracer["misses_written"].as_u64(), tracer["misses_seen"].as_u64());
    for e in &d.miss_events {
        let text = std::fs::read_to_string(out.join("misses").join(format!("k{}.txt", e.k)))
            .unwrap_or_else(|err| panic!("misses/k{}.txt: {err}", e.k));
        assert!(text.lines().any(|l| l.starts_with("verdict: ")), "k{}: {text}", e.k);
        assert_eq!(e.verdict.as_deref(), text.lines().find_map(|l| l.strip_prefix("verdict: ")));
    }
    // the run table shows the kinds and reasons
    let table = finstack::view::summary_text::run_table(&summary);
    assert!(table.contains("[platform/preempted by hog-core") && table.contains("[stack/blocked"), "{table}");
    // summary.json names the platform's settings of the controller's core
    let settings = summary.platform.as_ref().and_then(|p| p.settings.as_ref()).expect("platform.settings");
    assert_eq!(settings.controller_core, core);
    let irqs: Vec<u32> = irq_affinities()
        .into_iter()
        .filter(|(_, list)| finstack::rt::platform::cpu_list_contains(list, core))
        .map(|(irq, _)| irq)
        .collect();
    let named: Vec<u32> = settings.irqs_on_controller_core.iter().map(|i| i.irq).collect();
    assert!(named.iter().all(|i| irqs.contains(i)), "named {named:?}, allowed on core {core}: {irqs:?}");
    assert!(!named.is_empty() || irqs.is_empty(), "the IRQs allowed on core {core} are named: {irqs:?}");
}

#[test]
fn a_valve_driver_preempted_on_its_own_core_is_the_platform_s_by_its_own_clocks() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // 100 Hz with a 1 ms deadline: a hog on the valve driver's core ends at a random phase of
    // the period, and the newest command it held back then misses unless it was written in
    // the last 1 ms of the hog (one time in ten)
    let path = write_cfg(
        dir.path(),
        "valvehog",
        "[loop]\nduration_s = 3.5\ndeadline_s = 0.001\n[plant]\nmode = \"freerun\"\n",
    );
    let cfg = Config::load(Some(&path)).unwrap();
    let valve_core = cfg.rt.valve_core();
    assert_ne!(valve_core, cfg.rt.controller_core, "the default puts the valve driver on the I/O core");
    // between the valve driver (70) and the sentinel (99): the sentinel sees no stall, so only
    // the valve driver's own clocks can show whose the misses were
    let faults: Vec<String> =
        (0..4).map(|i| format!("hog:core{valve_core}@{}+30ms:fifo90", 1.0 + 0.5 * i as f64)).collect();
    let refs: Vec<&str> = faults.iter().map(String::as_str).collect();
    let summary = run(&path, &dir.path().join("run"), &prefix("vh"), &refs);
    let d = summary.deadline.as_ref().unwrap();
    let mut seen = Vec::new();
    for i in 0..faults.len() {
        seen.extend(in_window(&summary, i).0);
    }
    let hop_misses: Vec<_> = d
        .actuation_miss_events
        .iter()
        .filter(|a| !d.miss_events.iter().any(|r| r.k == a.k))
        .filter(|a| a.evidence.measured && a.evidence.woken_by_ns > a.release_ns)
        .collect();
    assert!(!hop_misses.is_empty(), "the hogs made actuation misses of on-time commands: {seen:?}");
    assert!(!seen.is_empty(), "they lie in the hogs' windows");
    for (detail, _) in &seen {
        assert_eq!(detail, "platform/preempted", "every miss in a hog's window: {seen:?}");
    }
}

#[test]
fn short_stalls_at_1_khz_are_the_platform_s_not_the_stack_s() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let path = write_cfg(
        dir.path(),
        "short",
        "[loop]\nduration_s = 5.0\nperiod_s = 0.001\n[plant]\nmode = \"freerun\"\nrate_hz = 1000.0\n",
    );
    let cfg = Config::load(Some(&path)).unwrap();
    let out = dir.path().join("run");
    // six 1.6 ms hogs above the sentinel's priority: each starts at a random phase of the
    // 1 ms period, and misses the next deadline unless it began in the first 0.35 ms of a cycle
    let faults: Vec<String> =
        (0..6).map(|i| format!("hog:core{}@{}+1.6ms", cfg.rt.controller_core, 1.0 + 0.5 * i as f64)).collect();
    let refs: Vec<&str> = faults.iter().map(String::as_str).collect();
    let summary = run(&path, &out, &prefix("sh"), &refs);
    let mut seen = Vec::new();
    for i in 0..faults.len() {
        seen.extend(in_window(&summary, i).0);
    }
    assert!(!seen.is_empty(), "a short hog caused a miss");
    assert!(
        seen.iter().all(|(d, _)| d.starts_with("platform/")),
        "every miss of a short hog is the platform's: {seen:?}"
    );
}

#[test]
fn no_process_of_the_stack_but_the_controller_and_its_sentinel_runs_on_the_controller_s_core() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (cfg_path, cfg) = freerun_cfg(dir.path(), "offcore", 6.0);
    let out = dir.path().join("run");
    let mut cmd = finstack(&["run", "--quiet", "--no-report", "--trace", "--ipc-prefix", &prefix("oc"), "--config"]);
    cmd.arg(&cfg_path).arg("--out").arg(&out);
    let mut launcher = cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    // once every process is up: the controller's report of readiness is its first telemetry
    std::thread::sleep(std::time::Duration::from_secs(3));
    let tree = process_tree(launcher.id());
    let core = cfg.rt.controller_core;
    let mut on_core = Vec::new();
    let mut names = std::collections::BTreeSet::new();
    for pid in &tree {
        for task in std::fs::read_dir(format!("/proc/{pid}/task")).into_iter().flatten().flatten() {
            let base = task.path();
            let Ok(status) = std::fs::read_to_string(base.join("status")) else { continue };
            let field = |k: &str| status.lines().find_map(|l| l.strip_prefix(k)).unwrap_or("").trim().to_string();
            let (name, allowed) = (field("Name:"), field("Cpus_allowed_list:"));
            names.insert(name.clone());
            if finstack::rt::platform::cpu_list_contains(&allowed, core) {
                on_core.push(name);
            }
        }
    }
    assert!(launcher.wait().unwrap().success());
    for expected in ["finstack", "fin-logger", "fin-tracer", "fin-plant", "fin-valve", "fin-controller", "fin-sentinel"]
    {
        assert!(names.contains(expected), "{expected} was running: {names:?}");
    }
    // the controller's loop and its sentinel (the controller's file-writing thread,
    // fin-ctl-state, is on the I/O core)
    on_core.sort();
    on_core.dedup();
    assert_eq!(on_core, ["fin-controller", "fin-sentinel"], "threads allowed on core {core}");
}

/// Every IRQ's `/proc/irq/<n>/smp_affinity_list`, by IRQ number.
fn irq_affinities() -> Vec<(u32, String)> {
    let mut v: Vec<(u32, String)> = std::fs::read_dir("/proc/irq")
        .unwrap()
        .filter_map(|e| {
            let e = e.ok()?;
            let irq = e.file_name().to_str()?.parse().ok()?;
            let list = std::fs::read_to_string(e.path().join("smp_affinity_list")).ok()?;
            Some((irq, list.trim().to_string()))
        })
        .collect();
    v.sort();
    v
}

/// The pids of `root` and every process below it.
fn process_tree(root: u32) -> Vec<u32> {
    let mut tree = vec![root];
    let mut i = 0;
    while i < tree.len() {
        let parent = tree[i];
        for entry in std::fs::read_dir("/proc").unwrap().flatten() {
            let Some(pid) = entry.file_name().to_str().and_then(|p| p.parse::<u32>().ok()) else { continue };
            let ppid = std::fs::read_to_string(format!("/proc/{pid}/stat"))
                .ok()
                .and_then(|s| s.rsplit_once(") ").and_then(|(_, rest)| rest.split(' ').nth(1)?.parse::<u32>().ok()));
            if ppid == Some(parent) && !tree.contains(&pid) {
                tree.push(pid);
            }
        }
        i += 1;
    }
    tree
}

#[test]
fn the_sentinels_stalls_reach_the_recording_and_their_histograms_standard_readers() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (cfg_path, cfg) = freerun_cfg(dir.path(), "witness", 3.0);
    let out = dir.path().join("run");
    let hog = format!("hog:core{}@1+30ms", cfg.rt.io_core);
    let summary = run(&cfg_path, &out, &prefix("wt"), &[&hog]);
    let d = summary.deadline.unwrap();
    let messages = mcap_messages(&out.join("recording.mcap"));
    for &core in &cfg.rt.stack_cores() {
        let report = json(&out.join(format!("sentinel-{core}.json")));
        let reported: Vec<(u64, u64)> = report["stalls"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| (s["release_ns"].as_u64().unwrap(), s["late_ns"].as_u64().unwrap()))
            .collect();
        let recorded: Vec<(u64, u64)> = topic(&messages, "stall")
            .iter()
            .filter(|s| s["core"] == core as u64)
            .map(|s| (s["release_ns"].as_u64().unwrap(), s["late_ns"].as_u64().unwrap()))
            .collect();
        // the sentinels start before the logger and stop after it: what they saw before it
        // subscribed and after it stopped is in their report only; in between, the recording
        // holds every stall the report holds, in order
        assert!(recorded.len() <= reported.len(), "core {core}");
        if let Some(first) = recorded.first() {
            let from = reported.iter().position(|s| s == first).expect("the first recorded stall is reported");
            let window = reported.get(from..from + recorded.len()).expect("the recorded stalls lie within the report");
            assert_eq!(recorded[..], window[..], "core {core}: the recording holds the report's stalls");
        }
        let threshold = report["threshold_ns"].as_u64().unwrap();
        assert_eq!(threshold, cfg.sentinel.threshold_ns());
        assert!(reported.iter().all(|&(_, late)| late > threshold), "core {core}: only stalls are kept");
        if core == cfg.rt.io_core {
            assert!(recorded.iter().any(|&(_, late)| late >= 20_000_000), "core {core}: the 30 ms hog is recorded");
        }
        // steal time once a second per core, as a topic of the recording
        let steal = topic(&messages, "steal").into_iter().filter(|s| s["core"] == core as u64).count();
        assert!(steal >= 1, "core {core}: steal samples");
    }
    // the sentinels' .hist files read with PyPI hdrhistogram: one value per wake-up
    let hists: Vec<std::path::PathBuf> =
        cfg.rt.stack_cores().iter().map(|c| out.join(format!("sentinel-{c}.hist"))).collect();
    let paths: Vec<&Path> = hists.iter().map(|p| p.as_path()).collect();
    let decoded = run_python(PY_HIST, &paths);
    for w in &d.sentinels {
        let h = &decoded[out.join(format!("sentinel-{}.hist", w.core)).to_str().unwrap()];
        assert_eq!(h["count"].as_u64().unwrap(), w.wakes, "core {}", w.core);
    }
}

#[test]
fn without_sentinels_the_controller_s_own_clocks_still_show_a_preemption() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let path = write_cfg(
        dir.path(),
        "unwatched",
        "[loop]\nduration_s = 3.0\n[plant]\nmode = \"freerun\"\n[sentinel]\nenabled = false\n",
    );
    let cfg = Config::load(Some(&path)).unwrap();
    let out = dir.path().join("run");
    let hog = format!("hog:core{}@1+50ms", cfg.rt.controller_core);
    let summary = run(&path, &out, &prefix("nw"), &[&hog]);
    let d = summary.deadline.as_ref().unwrap();
    assert!(d.sentinels.is_empty());
    assert!(!out.join(format!("sentinel-{}.json", cfg.rt.controller_core)).exists());
    let (seen, _) = in_window(&summary, 0);
    assert!(!seen.is_empty(), "the hog caused a miss");
    assert!(seen.iter().all(|(d, _)| d == "platform/preempted"), "{seen:?}");
    // the actuation misses have no clocks of their own: they take the response's cause
    assert_eq!(d.actuation_miss_events.len() as u64, d.actuation_misses);
}

#[test]
fn isolate_moves_or_records_each_setting_and_puts_everything_back() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let path = write_cfg(
        dir.path(),
        "isolate",
        "[loop]\nduration_s = 1.0\n[plant]\nmode = \"freerun\"\n[rt]\nisolate = true\n",
    );
    let cfg = Config::load(Some(&path)).unwrap();
    let core = cfg.rt.controller_core;
    let affinities = || -> Vec<(String, String)> {
        let mut v: Vec<(String, String)> = irq_affinities().into_iter().map(|(irq, l)| (irq.to_string(), l)).collect();
        v.push((
            "workqueue".into(),
            std::fs::read_to_string("/sys/devices/virtual/workqueue/cpumask").unwrap_or_default(),
        ));
        v
    };
    let before = affinities();
    let out = dir.path().join("run");
    let summary = run(&path, &out, &prefix("is"), &[]);
    assert_eq!(affinities(), before, "every affinity and the workqueue cpumask are as they were");
    let settings = summary.platform.and_then(|p| p.settings).expect("platform.settings");
    let isolate = settings.isolate.expect("platform.settings.isolate");
    // every IRQ allowed on the controller's core was moved or its refusal recorded
    for irq in &settings.irqs_on_controller_core {
        let what = format!("irq {}", irq.irq);
        let seen = isolate.moved.contains(&what) || isolate.refused.iter().any(|r| r.starts_with(&format!("{what}:")));
        assert!(seen, "{what} (on core {core}) moved or refused: {isolate:?}");
    }
    if settings.workqueue_cpumask.is_some() {
        let wq = isolate.moved.iter().chain(&isolate.refused).any(|m| m.starts_with("workqueue cpumask"));
        assert!(wq, "the workqueue cpumask moved or refused: {isolate:?}");
    }
    assert!(isolate.restored, "{isolate:?}");
}

#[test]
fn a_sentinel_must_rank_above_the_stack() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_cfg(dir.path(), "lowsentinel", "[sentinel]\npriority = 80\n");
    let out = finstack(&["check", "--config"]).arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("sentinel.priority = 80") && err.contains("above every stack process"), "{err}");
}
