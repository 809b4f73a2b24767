//! The two phases of a bench pair, baseline then stack, on the same settings, and what they
//! add up to over all pairs.

use std::collections::BTreeMap;
use std::path::Path;

use super::cyclictest::Cyclictest;
use super::recording::{hop_histogram, write_stack_interval_logs};
use super::schema::{MeasureFigures, PairRatios, Phase};
use super::{out_err, Bench, BenchError};
use crate::data::summary::DeadlineSection;
use crate::ops::baseline::{run_timer_baseline, BaselineResult};
use crate::ops::launcher::{run_stack, RunOptions};
use crate::rt::latency::{read_hist_file, write_hgrm_files, LatencyFigures, LatencyHistogram};
use crate::rt::RtReport;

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
}

impl Results {
    fn merge(&mut self, measure: &str, kind: &str, h: &LatencyHistogram) {
        self.merged.entry((measure.to_string(), kind.to_string())).or_default().add(h);
    }
}

/// The platform baseline of pair `pair`, with cyclictest beside it when installed. Returns its
/// wake figures, for the pair's ratios.
pub(super) fn baseline_phase(b: &Bench, pair: u32, results: &mut Results) -> Result<LatencyFigures, BenchError> {
    let dir = b.opts.out.join(format!("pair-{pair}-baseline"));
    std::fs::create_dir_all(&dir).map_err(|e| out_err(&dir, e))?;
    let mut ct = Cyclictest::start(&b.cfg, b.period_ns, b.opts.duration_s, &dir.join("cyclictest.json"));
    let base = run_timer_baseline(&b.request, b.period_ns, b.deadline_ns, b.cycles)?;
    let ct_hist = ct.as_mut().and_then(Cyclictest::finish);
    write_baseline_files(&dir, pair, &base, ct_hist.as_ref())?;
    results.scheduling.insert("baseline".to_string(), base.rt.clone());
    results.merge("wake", "baseline", &base.wake);
    if let Some(h) = &ct_hist {
        results.merge("wake", "cyclictest", h);
    }
    let measures = BTreeMap::from([("wake".to_string(), MeasureFigures::of(&base.wake, b.deadline_ns, "wake"))]);
    results.phases.push(Phase {
        pair,
        kind: "baseline".into(),
        measures,
        skipped_periods: base.skipped_periods,
        miss_events: base.miss_events.clone(),
        cyclictest: ct_hist.as_ref().map(|h| MeasureFigures::of(h, b.deadline_ns, "cyclictest")),
        dir: dir.display().to_string(),
    });
    Ok(base.wake.figures())
}

/// `wake.hgrm` (and `cyclictest.hgrm`) and the 1 s interval log `wake.hlog`.
fn write_baseline_files(
    dir: &Path,
    pair: u32,
    base: &BaselineResult,
    cyclictest: Option<&LatencyHistogram>,
) -> Result<(), BenchError> {
    let mut named = vec![("wake", base.wake.clone())];
    named.extend(cyclictest.map(|h| ("cyclictest", h.clone())));
    write_hgrm_files(dir, &named).map_err(|e| out_err(dir, e))?;
    if base.samples.is_empty() {
        return Ok(());
    }
    let hlog = dir.join("wake.hlog");
    let comment = format!("finstack bench pair {pair}: platform baseline wake (ns), 1 s intervals");
    let offset = crate::stack::logger::epoch_offset_ns();
    crate::rt::latency::write_interval_log(&hlog, &base.samples, offset, &comment).map_err(|e| out_err(&hlog, e))
}

/// The full stack of pair `pair` (`finstack run`, plant in freerun), compared with the pair's
/// baseline wake figures `baseline_wake`.
pub(super) fn stack_phase(
    b: &Bench,
    pair: u32,
    baseline_wake: &LatencyFigures,
    results: &mut Results,
) -> Result<(), BenchError> {
    let dir = b.opts.out.join(format!("pair-{pair}-stack"));
    let mut cfg = b.cfg.clone();
    cfg.name = format!("{}-bench-{pair}", b.cfg.name);
    let run_opts =
        RunOptions { out: dir.clone(), exe: b.opts.finstack_exe.clone(), progress: false, ..RunOptions::default() };
    let summary = run_stack(&cfg, &run_opts).map_err(|source| BenchError::Stack { pair, source })?;
    let mut measures = read_stack_measures(&dir, b.deadline_ns, results)?;
    write_stack_interval_logs(&dir, pair)?;
    if let Some(h) = hop_histogram(&dir) {
        measures.insert("hop".to_string(), MeasureFigures::of(&h, b.deadline_ns, "hop"));
        results.merge("hop", "stack", &h);
        write_hgrm_files(&dir, &[("hop", h)]).map_err(|e| out_err(&dir, e))?;
    }
    let deadline: DeadlineSection =
        summary.deadline.ok_or_else(|| out_err(&dir, "summary.json has no deadline section"))?;
    if let Some(p) = summary.platform {
        results.scheduling.extend(p.processes);
    }
    results.ratios.push(PairRatios::of(pair, &measures["wake"].latency, baseline_wake));
    results.phases.push(Phase {
        pair,
        kind: "stack".into(),
        measures,
        skipped_periods: deadline.skipped_periods,
        miss_events: deadline.miss_events,
        cyclictest: None,
        dir: dir.display().to_string(),
    });
    Ok(())
}

/// The figures of each `.hist` the stack wrote in `dir`, merged into `results` on the way.
fn read_stack_measures(
    dir: &Path,
    deadline_ns: u64,
    results: &mut Results,
) -> Result<BTreeMap<String, MeasureFigures>, BenchError> {
    let mut measures = BTreeMap::new();
    for m in STACK_MEASURES {
        let path = dir.join(format!("{m}.hist"));
        let h = read_hist_file(&path).map_err(|e| out_err(&path, e))?;
        measures.insert(m.to_string(), MeasureFigures::of(&h, deadline_ns, m));
        results.merge(m, "stack", &h);
    }
    Ok(measures)
}
