//! The phases of a bench pair — the bare timer loop, cyclictest in a phase of its own, the
//! stack (or the two variants of a `--compare`) — on the same settings, and what they add up
//! to over all pairs.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, sync_channel, SyncSender};
use std::sync::Arc;

use super::cyclictest::Cyclictest;
use super::recording::{hop_histogram, write_stack_interval_logs};
use super::schema::{MeasureFigures, PairRatios, Phase};
use super::{out_err, Bench, BenchError, StackVariant};
use crate::baseline::{run_timer_baseline, BaselineResult};
use crate::launcher::{run_stack, RunOptions};
use finstack_config::Config;
use finstack_data::attribution::{
    apply_verdict, attribute, ByCause, Cause, CoreStalls, MissEvent, PlatformKind, Shares, TraceVerdict,
};
use finstack_data::summary::DeadlineSection;
use finstack_rt::latency::{read_hist_file, write_hgrm_files, LatencyFigures, LatencyHistogram, Outlier};
use finstack_rt::RtReport;
use finstack_stack::tracer::{LateWake, Tracer, TracerReport};

/// The stack's measures, as its `.hist` files name them.
const STACK_MEASURES: [&str; 7] = ["wake", "compute", "response", "actuation", "state_age", "wake_co", "response_co"];

/// What the pairs measured so far.
#[derive(Default)]
pub(super) struct Results {
    /// Every phase, in the order run.
    pub phases: Vec<Phase>,
    /// Merged over the pairs: (measure, `baseline`|`stack`|`cyclictest`) → histogram.
    pub merged: BTreeMap<(String, String), LatencyHistogram>,
    /// Scheduling obtained: `baseline` and each stack process.
    pub scheduling: BTreeMap<String, RtReport>,
    /// Stack/baseline ratios, pair by pair.
    pub ratios: Vec<PairRatios>,
    /// Misses by cause per stack kind and measure (`response`, `actuation`), over all pairs.
    pub by_cause: BTreeMap<(String, String), ByCause>,
    /// Cycles, skips of the stack's own, over all phases of the kind measured.
    pub stack_cycles: u64,
    /// …
    pub stack_skips: u64,
    /// `--fins`: per stack kind, what the growth table needs beside the histograms.
    pub growth: BTreeMap<String, super::fins::GrowthAcc>,
}

impl Results {
    fn merge(&mut self, measure: &str, kind: &str, h: &LatencyHistogram) {
        self.merged.entry((measure.to_string(), kind.to_string())).or_default().add(h);
    }
}

/// The platform baseline of pair `pair`: the bare timer loop alone on the controller's core
/// and priority. Returns its wake figures, for the pair's ratios. Its late wake-ups are the
/// platform's by definition: the loop is its own witness. With `[trace] enabled` each of
/// them gets its window of the kernel trace and a verdict (`misses/k<k>.txt`, `tracer.json`),
/// which names the kind: preempted (by whom), interrupts, or a late timer.
pub(super) fn baseline_phase(b: &Bench, pair: u32, results: &mut Results) -> Result<LatencyFigures, BenchError> {
    let dir = b.opts.out.join(format!("pair-{pair}-baseline"));
    std::fs::create_dir_all(&dir).map_err(|e| out_err(&dir, e))?;
    let sentinels = BesideSentinels::start(b, &dir)?;
    let tracer = b.cfg.trace.enabled.then(|| BaselineTracer::start(&b.cfg, &dir));
    let late = tracer.as_ref().map(|t| t.late.clone());
    let base = run_timer_baseline(&b.request, b.period_ns, b.deadline_ns, b.baseline_cycles, late);
    let trace = tracer.map(BaselineTracer::finish);
    drop(sentinels);
    let base = base?;
    if let Some(report) = &trace {
        let path = dir.join(finstack_stack::tracer::REPORT_FILE);
        let text = serde_json::to_string_pretty(report).map_err(|e| out_err(&path, e))?;
        std::fs::write(&path, text).map_err(|e| out_err(&path, e))?;
    }
    write_baseline_files(&dir, pair, &base)?;
    results.scheduling.insert("baseline".to_string(), base.rt.clone());
    results.merge("wake", "baseline", &base.wake);
    let measures = BTreeMap::from([("wake".to_string(), MeasureFigures::of(&base.wake, b.deadline_ns, "wake"))]);
    let core = b.cfg.rt.controller_core as u32;
    let verdicts = trace.as_ref().map_or(&[][..], |t| t.verdicts.as_slice());
    let miss_events = base
        .miss_events
        .iter()
        .map(|o| baseline_event(o, b.deadline_ns, core, verdicts.iter().find(|v| v.k == o.k)))
        .collect();
    results.phases.push(Phase {
        pair,
        kind: "baseline".into(),
        measures,
        skipped_periods: base.skipped_periods,
        miss_events,
        by_cause: None,
        cyclictest: None,
        dir: dir.display().to_string(),
    });
    Ok(base.wake.figures())
}

/// A late wake-up of the bare timer loop: the platform's (nothing of the stack's runs in it),
/// of the kind its trace `verdict` shows — `apply_verdict`'s rules: another task holding the
/// core for the overrun is `preempted` (by it), a core with no event at all for it is a late
/// timer — or interrupts covering the overrun; without a verdict, or when none of these
/// covers the overrun, a late timer (`timer_late`). A process of the stack's own holding it
/// (a sentinel beside the loop) stays what the verdict says: the stack's.
fn baseline_event(o: &Outlier, deadline_ns: u64, core: u32, verdict: Option<&TraceVerdict>) -> MissEvent {
    let mut e = attribute(o, deadline_ns, &[core], &CoreStalls::default());
    if let Some(v) = verdict {
        apply_verdict(&mut e, deadline_ns, v);
        if e.cause == Cause::Unexplained
            && e.overrun_ns(deadline_ns) > 0
            && v.interrupts_ns >= e.overrun_ns(deadline_ns)
        {
            (e.cause, e.kind) = (Cause::Platform, Some(PlatformKind::Interrupts));
        }
    }
    if e.cause == Cause::Unexplained {
        (e.cause, e.kind) = (Cause::Platform, Some(PlatformKind::TimerLate));
    }
    let whose = o.value_ns;
    e.shares = match e.cause {
        Cause::Stack => Shares { stack_ns: whose, ..Shares::default() },
        _ => Shares { platform_ns: whose, ..Shares::default() },
    };
    e
}

/// An in-process `fin-tracer` beside the baseline loop, on the I/O core: the loop's late
/// wake-ups reach it through a channel.
struct BaselineTracer {
    late: SyncSender<LateWake>,
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<TracerReport>,
}

impl BaselineTracer {
    /// Starts it (its trace running) before it returns; without root or tracefs its report
    /// says why, and the phase runs on untraced.
    fn start(cfg: &Config, dir: &Path) -> Self {
        let (late, feed) = sync_channel(4096);
        let (ready_tx, ready) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let (cfg, dir, stopped) = (cfg.clone(), dir.to_path_buf(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("fin-tracer".into())
            .spawn(move || {
                let _ = core_affinity::set_for_current(core_affinity::CoreId { id: cfg.rt.io_core });
                match Tracer::for_thread(&cfg, &dir, crate::baseline::THREAD_NAME, feed) {
                    Ok(mut t) => {
                        let _ = ready_tx.send(());
                        t.run_while(|| !stopped.load(Ordering::Relaxed));
                        t.report()
                    }
                    Err(e) => {
                        eprintln!("finstack bench: the baseline runs untraced: {e}");
                        let _ = ready_tx.send(());
                        finstack_stack::tracer::unavailable(&cfg, &e)
                    }
                }
            })
            .expect("a thread starts");
        let _ = ready.recv();
        Self { late, stop, thread }
    }

    /// Stops it once the trace has passed the loop's end, and returns its report.
    fn finish(self) -> TracerReport {
        std::thread::sleep(std::time::Duration::from_millis(100));
        self.stop.store(true, Ordering::Relaxed);
        drop(self.late);
        self.thread.join().unwrap_or_default()
    }
}

/// Debian's cyclictest as an external cross-check, in a phase of its own (run beside the
/// baseline on the same core and priority, each would perturb the other).
pub(super) fn cyclictest_phase(b: &Bench, pair: u32, results: &mut Results) -> Result<(), BenchError> {
    let dir = b.opts.out.join(format!("pair-{pair}-cyclictest"));
    std::fs::create_dir_all(&dir).map_err(|e| out_err(&dir, e))?;
    let _sentinels = BesideSentinels::start(b, &dir)?;
    let Some(mut ct) =
        Cyclictest::start(&b.cfg, b.period_ns, b.opts.baseline_duration_s(), &dir.join("cyclictest.json"))
    else {
        return Ok(());
    };
    let Some(h) = ct.finish() else { return Ok(()) };
    write_hgrm_files(&dir, &[("cyclictest", h.clone())]).map_err(|e| out_err(&dir, e))?;
    results.merge("wake", "cyclictest", &h);
    let figures = MeasureFigures::of(&h, b.deadline_ns, "cyclictest");
    results.phases.push(Phase {
        pair,
        kind: "cyclictest".into(),
        measures: BTreeMap::from([("wake".to_string(), figures)]),
        skipped_periods: 0,
        miss_events: Vec::new(),
        by_cause: None,
        cyclictest: Some(figures),
        dir: dir.display().to_string(),
    });
    Ok(())
}

/// The stack's sentinels (one per core it uses, as `finstack run` starts them) running beside
/// a baseline or cyclictest phase, so that the platform is measured as the stack meets it: a
/// core whose sentinel wakes every 250 µs never drops into deep idle, and the sentinel's own
/// wake-ups are there to interfere. None when `[sentinel] enabled = false`. Stopped (SIGTERM,
/// then waited for) when dropped; their reports go to the phase's directory.
struct BesideSentinels {
    children: Vec<std::process::Child>,
    /// Their iceoryx2 prefix, of this bench process alone.
    prefix: String,
}

impl BesideSentinels {
    fn start(b: &Bench, dir: &Path) -> Result<Self, BenchError> {
        let mut me = Self { children: Vec::new(), prefix: format!("fbase{}_", std::process::id()) };
        if !b.cfg.sentinel.enabled {
            return Ok(me);
        }
        let config = b.opts.out.join("config.toml");
        for core in b.cfg.rt.stack_cores() {
            let mut cmd = std::process::Command::new(&b.opts.finstack_exe);
            cmd.args(["service", "sentinel", "--core", &core.to_string(), "--ipc-prefix", &me.prefix, "--config"])
                .arg(&config)
                .arg("--out")
                .arg(dir)
                .stdin(std::process::Stdio::null())
                .stdout(std::process::Stdio::piped());
            let mut child = crate::child::spawn(&mut cmd, crate::child::Signal::TERM)
                .map_err(|e| out_err(&b.opts.finstack_exe, e))?;
            // its READY line: the sentinel's loop is about to start
            let mut line = String::new();
            let stdout = child.stdout.take().expect("piped");
            let _ = std::io::BufRead::read_line(&mut std::io::BufReader::new(stdout), &mut line);
            me.children.push(child);
        }
        Ok(me)
    }
}

impl Drop for BesideSentinels {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = crate::child::stop(c, crate::child::Target::Process, std::time::Duration::from_secs(5));
        }
        if !self.children.is_empty() {
            let _ = finstack_wire::ipc::clean_up_domain(&self.prefix);
        }
    }
}

/// `wake.hgrm` and the 1 s interval log `wake.hlog`.
fn write_baseline_files(dir: &Path, pair: u32, base: &BaselineResult) -> Result<(), BenchError> {
    write_hgrm_files(dir, &[("wake", base.wake.clone())]).map_err(|e| out_err(dir, e))?;
    if base.samples.is_empty() {
        return Ok(());
    }
    let hlog = dir.join("wake.hlog");
    let comment = format!("finstack bench pair {pair}: platform baseline wake (ns), 1 s intervals");
    let offset = finstack_wire::recording::epoch_offset_ns();
    finstack_rt::latency::write_interval_log(&hlog, &base.samples, offset, &comment).map_err(|e| out_err(&hlog, e))
}

/// The full stack of pair `pair` (`finstack run`, plant in freerun) as `variant` sets it up,
/// compared with the pair's baseline wake figures `baseline_wake` when there is a baseline.
pub(super) fn stack_phase(
    b: &Bench,
    pair: u32,
    variant: &StackVariant,
    baseline_wake: Option<&LatencyFigures>,
    results: &mut Results,
) -> Result<(), BenchError> {
    let kind = variant.kind.as_str();
    let dir = b.opts.out.join(format!("pair-{pair}-{kind}"));
    let mut cfg = b.cfg.clone();
    cfg.name = format!("{}-bench-{pair}", b.cfg.name);
    variant.apply(&mut cfg);
    let run_opts = RunOptions {
        out: dir.clone(),
        exe: b.opts.finstack_exe.clone(),
        progress: false,
        per_fin_processes: variant.per_fin_processes,
        launcher_unpinned: variant.launcher_unpinned,
        ..RunOptions::default()
    };
    let summary = run_stack(&cfg, &run_opts).map_err(|source| BenchError::Stack { pair, source })?;
    if !b.opts.fins.is_empty() {
        results.growth.entry(kind.to_string()).or_default().add_phase(&dir, variant, &summary)?;
    }
    let cycles = summary.cycles;
    let mut measures = read_stack_measures(&dir, kind, b.deadline_ns, results)?;
    write_stack_interval_logs(&dir, pair)?;
    if let Some(h) = hop_histogram(&dir) {
        measures.insert("hop".to_string(), MeasureFigures::of(&h, b.deadline_ns, "hop"));
        results.merge("hop", kind, &h);
        write_hgrm_files(&dir, &[("hop", h)]).map_err(|e| out_err(&dir, e))?;
    }
    let deadline: DeadlineSection =
        summary.deadline.ok_or_else(|| out_err(&dir, "summary.json has no deadline section"))?;
    if let Some(p) = summary.platform {
        results.scheduling.extend(p.processes);
    }
    if let Some(base) = baseline_wake {
        results.ratios.push(PairRatios::of(pair, &measures["wake"].latency, base));
    }
    for (measure, events) in [("response", &deadline.miss_events), ("actuation", &deadline.actuation_miss_events)] {
        let mut by = ByCause::of(events);
        let counted = if measure == "response" { deadline.response_misses } else { deadline.actuation_misses };
        by.add(Cause::Unexplained, counted.saturating_sub(by.total()));
        if let Some(m) = measures.get_mut(measure) {
            *m = m.with_causes(by);
        }
        results.by_cause.entry((kind.to_string(), measure.to_string())).or_default().merge(&by);
    }
    if kind == "stack" || b.opts.compare.is_some() || !b.opts.fins.is_empty() {
        results.stack_cycles += cycles;
        results.stack_skips += deadline.skips_by_cause.stack;
    }
    results.phases.push(Phase {
        pair,
        kind: kind.into(),
        measures,
        skipped_periods: deadline.skipped_periods,
        miss_events: deadline.miss_events,
        by_cause: Some(deadline.by_cause),
        cyclictest: None,
        dir: dir.display().to_string(),
    });
    Ok(())
}

/// The figures of each `.hist` the stack wrote in `dir`, merged into `results` on the way.
fn read_stack_measures(
    dir: &Path,
    kind: &str,
    deadline_ns: u64,
    results: &mut Results,
) -> Result<BTreeMap<String, MeasureFigures>, BenchError> {
    let mut measures = BTreeMap::new();
    for m in STACK_MEASURES {
        let path = dir.join(format!("{m}.hist"));
        let h = read_hist_file(&path).map_err(|e| out_err(&path, e))?;
        measures.insert(m.to_string(), MeasureFigures::of(&h, deadline_ns, m));
        results.merge(m, kind, &h);
    }
    Ok(measures)
}
