//! The deadline proof with ground truth: misses whose cause is known in advance, and the
//! sentinels' attribution of them.
//!
//! - `hog:core<N>` takes the controller's core with a SCHED_FIFO spinner at the sentinels'
//!   priority: the platform's by construction, so every miss it causes must say `platform`;
//! - `stall:controller` makes the controller burn inside one cycle while its core is free:
//!   the stack's own, so every miss it causes must say `stack`.
//!
//! The tests assert causes, counts and files, never a latency.

use std::path::Path;

use finstack::data::attribution::Cause;
use finstack::{Config, RunSummary};

mod common;
use common::*;

/// A freerun sine at 100 Hz for `duration_s`.
fn freerun_cfg(dir: &Path, name: &str, duration_s: f64) -> (std::path::PathBuf, Config) {
    let path = write_cfg(dir, name, &format!("[loop]\nduration_s = {duration_s}\n[plant]\nmode = \"freerun\"\n"));
    let cfg = Config::load(Some(&path)).unwrap();
    (path, cfg)
}

fn run(cfg: &Path, out: &Path, pfx: &str, faults: &[&str]) -> RunSummary {
    let mut cmd = finstack(&["run", "--quiet", "--no-report", "--ipc-prefix", pfx, "--config"]);
    cmd.arg(cfg).arg("--out").arg(out);
    for f in faults {
        cmd.args(["--fault", f]);
    }
    run_ok(&mut cmd);
    RunSummary::read(&out.join("summary.json")).unwrap()
}

#[test]
fn a_hog_of_the_core_is_the_platform_s_and_a_stall_of_the_controller_the_stack_s() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (cfg_path, cfg) = freerun_cfg(dir.path(), "groundtruth", 6.0);
    let out = dir.path().join("run");
    let hog = format!("hog:core{}@2+60ms", cfg.rt.controller_core);
    let summary = run(&cfg_path, &out, &prefix("gt"), &[&hog, "stall:controller@4+40ms"]);
    let d = summary.deadline.as_ref().expect("a run has a deadline section");
    let f = summary.faults.as_ref().unwrap();

    // each fault caused misses, and each was classified as its ground truth says
    let [hog_r, stall_r] = &f.injected[..] else { panic!("two injected faults: {:?}", f.injected) };
    let hog_causes = hog_r.causes.expect("a hog is classified");
    assert!(hog_causes.platform >= 1, "the 60 ms hog caused a miss: {hog_r:?}");
    assert_eq!(hog_causes.stack, 0, "every miss of the hog is the platform's: {hog_r:?}\n{d:#?}");
    let stall_causes = stall_r.causes.expect("a stall is classified");
    assert!(stall_causes.stack >= 1, "the 40 ms stall caused a miss: {stall_r:?}");
    assert_eq!(stall_causes.platform, 0, "every miss of the stall is the stack's: {stall_r:?}\n{d:#?}");

    // every miss is attributed, and the causes add up
    assert_eq!(d.by_cause.total(), d.misses, "by_cause adds up to misses");
    assert_eq!(d.miss_events.len() as u64, d.response_misses);
    for e in d.miss_events.iter().chain(&d.actuation_miss_events) {
        if e.cause == Cause::Platform {
            assert!(
                e.core_stall_ns >= e.overrun_ns(d.deadline_ns),
                "a platform miss has a stall >= its overrun: {e:?}"
            );
        }
    }
    // the platform's evidence: the sentinel of the hogged core saw the hog
    let watched: Vec<u32> = d.sentinels.iter().map(|w| w.core).collect();
    let cores: Vec<u32> = cfg.rt.stack_cores().iter().map(|&c| c as u32).collect();
    assert_eq!(watched, cores, "a sentinel on every core the stack uses");
    let hogged = d.sentinels.iter().find(|w| w.core == cfg.rt.controller_core as u32).unwrap();
    assert!(hogged.longest_stall_ns >= 40_000_000, "the sentinel saw the 60 ms hog: {hogged:?}");
    assert!(d.sentinels.iter().all(|w| w.source == "report" && w.wakes > 0));
    assert_eq!(d.steal_ns_by_core.len(), cores.len(), "steal time per core: {:?}", d.steal_ns_by_core);

    // summary.json carries the keys by name
    let raw = json(&out.join("summary.json"));
    for key in ["miss_events", "actuation_miss_events", "skip_events"] {
        for e in raw["deadline"][key].as_array().unwrap() {
            assert!(e["cause"] == "platform" || e["cause"] == "stack", "{key}: {e}");
            assert!(e["core_stall_ns"].is_u64(), "{key}: {e}");
        }
    }
    assert_eq!(
        raw["deadline"]["by_cause"]["platform"].as_u64().unwrap()
            + raw["deadline"]["by_cause"]["stack"].as_u64().unwrap(),
        raw["deadline"]["misses"].as_u64().unwrap()
    );
    // the run table shows the causes
    let table = finstack::view::summary_text::run_table(&summary);
    // (a stack miss says "[stack]", or "[stack: its core stalled only …]" when the noisy host
    // stalled the core a little at the same time)
    assert!(table.contains("[platform: core") && table.contains("[stack"), "{table}");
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
fn without_sentinels_every_miss_is_the_stack_s() {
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
    let d = summary.deadline.unwrap();
    assert!(d.sentinels.is_empty());
    assert!(!out.join(format!("sentinel-{}.json", cfg.rt.controller_core)).exists());
    assert!(d.misses >= 1, "the hog caused a miss");
    assert_eq!(d.by_cause.platform, 0, "nothing can show a miss to be the platform's: {d:#?}");
    assert_eq!(d.by_cause.stack, d.misses);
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
