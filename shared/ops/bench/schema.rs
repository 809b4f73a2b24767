//! `bench.json`: what a bench measured, in a form a script can compare across machines and
//! runs. Its keys are a published format: rename nothing.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::load::Load;
use crate::ipc_bench::{HopResult, PingPongResult};
use finstack_data::attribution::{ByCause, MissEvent};
use finstack_rt::latency::{LatencyFigures, LatencyHistogram};
use finstack_rt::platform::HostInfo;
use finstack_rt::RtReport;

/// A measure's figures in `bench.json`: the latency figures plus misses per million cycles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeasureFigures {
    /// Latency figures, ns.
    #[serde(flatten)]
    pub latency: LatencyFigures,
    /// Values above the deadline (deadline-bound measures only, see [`DEADLINE_MEASURES`]).
    /// For the stack's `response` and `actuation` this is the exact count of its late cycles,
    /// the total of `by_cause` ([`MeasureFigures::with_causes`]); for the other measures it is
    /// read from the histogram, at its resolution (3 significant digits: a value up to 0.1 %
    /// under the deadline shares the deadline's bucket and counts).
    pub misses: u64,
    /// `misses` per million values.
    pub misses_per_million: f64,
    /// `response` and `actuation` of the stack: the misses by cause
    /// ([`finstack_data::attribution`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by_cause: Option<ByCause>,
}

/// The measures a deadline applies to (DESIGN.md §3); for the others `misses` is 0.
pub const DEADLINE_MEASURES: [&str; 6] = ["wake", "response", "actuation", "wake_co", "response_co", "cyclictest"];

impl MeasureFigures {
    /// The figures of `measure`'s histogram `h`, misses counted against `deadline_ns`.
    pub fn of(h: &LatencyHistogram, deadline_ns: u64, measure: &str) -> Self {
        let f = h.figures();
        let misses = if DEADLINE_MEASURES.contains(&measure) {
            h.histogram().count_between(deadline_ns + 1, finstack_rt::latency::HIGHEST_NS)
        } else {
            0
        };
        Self { latency: f, misses, misses_per_million: 0.0, by_cause: None }.with_misses(misses)
    }

    /// These figures with the misses `by` cause, counted from the run's own per-cycle values:
    /// `misses` becomes their total, so that a late cycle is never counted in the table
    /// without a cause.
    pub fn with_causes(self, by: ByCause) -> Self {
        Self { by_cause: Some(by), ..self.with_misses(by.total()) }
    }

    fn with_misses(self, misses: u64) -> Self {
        let n = self.latency.count;
        Self { misses, misses_per_million: if n == 0 { 0.0 } else { misses as f64 * 1e6 / n as f64 }, ..self }
    }
}

/// One phase of the bench.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Phase {
    /// Pair number from 1.
    pub pair: u32,
    /// `baseline`, `cyclictest`, `stack`, or a variant of the stack in a `--compare` bench
    /// (see [`super::Compare`]).
    pub kind: String,
    /// Per measure.
    pub measures: BTreeMap<String, MeasureFigures>,
    /// Releases skipped.
    pub skipped_periods: u64,
    /// Late cycles by number: the stack's response misses with their causes; the baseline's
    /// late wake-ups (the platform's by definition: the loop is the witness itself).
    pub miss_events: Vec<MissEvent>,
    /// The stack's response and actuation misses by cause.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by_cause: Option<ByCause>,
    /// cyclictest's figures (its own phase, when installed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cyclictest: Option<MeasureFigures>,
    /// Where the phase's files are.
    pub dir: String,
}

/// Stack/baseline ratios of one pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairRatios {
    /// Pair number.
    pub pair: u32,
    /// stack wake p50 / baseline wake p50.
    pub wake_p50: f64,
    /// stack wake p99 / baseline wake p99.
    pub wake_p99: f64,
    /// stack wake p99.9 / baseline wake p99.9.
    pub wake_p999: f64,
}

impl PairRatios {
    /// The ratios of pair `pair`; 0 where the baseline figure is 0 (no ratio to speak of).
    pub fn of(pair: u32, stack_wake: &LatencyFigures, baseline_wake: &LatencyFigures) -> Self {
        let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        Self {
            pair,
            wake_p50: ratio(stack_wake.p50, baseline_wake.p50),
            wake_p99: ratio(stack_wake.p99, baseline_wake.p99),
            wake_p999: ratio(stack_wake.p999, baseline_wake.p999),
        }
    }
}

/// The external tools the bench used, and whether they were there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tools {
    /// The load profile asked for.
    pub load: Load,
    /// The stress-ng command run, or why none was.
    pub stress_ng: String,
    /// Whether cyclictest was found.
    pub cyclictest_available: bool,
}

/// `bench.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// Config name.
    pub config: String,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Period, ns.
    pub period_ns: u64,
    /// Deadline, ns.
    pub deadline_ns: u64,
    /// Length of each phase, s.
    pub phase_duration_s: f64,
    /// Pairs.
    pub pairs: u32,
    /// Load and tools.
    pub tools: Tools,
    /// The host.
    pub host: HostInfo,
    /// Scheduling obtained: `baseline` and each stack process.
    pub scheduling: BTreeMap<String, RtReport>,
    /// Every phase.
    pub phases: Vec<Phase>,
    /// Merged over all pairs: measure → {"baseline"|"stack"|"cyclictest"} → figures.
    pub table: BTreeMap<String, BTreeMap<String, MeasureFigures>>,
    /// Pair-by-pair ratios.
    pub ratios: Vec<PairRatios>,
    /// The deadline proof over all stack phases: whose each miss was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub headline: Option<Headline>,
    /// The A/B comparison run instead of baseline/stack pairs (`sentinel`,
    /// `valve-placement`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compare: Option<String>,
    /// Length of each baseline and cyclictest phase, s.
    #[serde(default)]
    pub baseline_duration_s: f64,
    /// The IPC hop comparison.
    pub ipc: Vec<HopResult>,
    /// The IPC ping-pong (busy-polling both sides, round trip over 2), per placement.
    #[serde(default)]
    pub ipc_ping_pong: Vec<PingPongResult>,
    /// Wall time of the whole bench, s.
    pub wall_time_s: f64,
    /// `--fins`: how the cost grows with fins, one row per fin count and layout.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fins_growth: Vec<GrowthRow>,
}

/// One fin count and layout of `finstack bench --fins`, over all its phases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GrowthRow {
    /// Fins driven.
    pub fins: u32,
    /// `one-controller` (one process for every fin) or `per-fin` (a process set per fin).
    pub layout: String,
    /// The phases' kind in `phases` and `table`.
    pub kind: String,
    /// Release → command sent: per cycle the last fin's (one controller), per fin and cycle
    /// (per-fin).
    pub response: LatencyFigures,
    /// Release → valve output applied, likewise.
    pub actuation: LatencyFigures,
    /// Wake → command sent, per cycle: all fins' steps (one controller), one fin's (per-fin).
    pub compute: LatencyFigures,
    /// Compute p50 per fin, ns: the mean of the fins' own steps' p50 (one controller), the
    /// per-fin controllers' p50 (per-fin).
    pub compute_per_fin_p50_ns: f64,
    /// CPU time per second of run of each process name (instances summed), ms/s, the mean of
    /// the phases.
    pub cpu_ms_per_s: BTreeMap<String, f64>,
    /// Response misses by cause.
    pub response_by_cause: ByCause,
    /// Actuation misses by cause.
    pub actuation_by_cause: ByCause,
    /// What each fin beyond the fewest fins of this layout adds to `compute` p50, ns:
    /// (p50 − p50 of the fewest) / (fins − the fewest). `None` on the fewest's own row.
    #[serde(default)]
    pub compute_added_per_fin_p50_ns: Option<f64>,
}

/// The headline of `bench.json`: the misses no evidence explains (the figure of merit), the
/// stack's own and the platform's, per million cycles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Headline {
    /// Cycles run by the stack phases.
    pub cycles: u64,
    /// Response and actuation misses no evidence explains.
    #[serde(default)]
    pub unexplained_misses: u64,
    /// … per million cycles.
    #[serde(default)]
    pub unexplained_misses_per_million: f64,
    /// Response and actuation misses that were the stack's own.
    pub stack_misses: u64,
    /// … per million cycles.
    pub stack_misses_per_million: f64,
    /// Misses the platform's evidence covers (preempted, stolen, a late timer a sentinel saw).
    pub platform_misses: u64,
    /// … per million cycles.
    pub platform_misses_per_million: f64,
    /// Skipped periods whose skip was the stack's own.
    pub stack_skips: u64,
    /// Late wake-ups of the bare timer loop (baseline phases), per million.
    pub baseline_misses_per_million: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use finstack_rt::latency::LatencyHistogram;

    #[test]
    fn a_measure_with_causes_counts_its_late_cycles_exactly_not_by_histogram_bucket() {
        // 9.999 ms is on time at a 10 ms deadline, but shares the deadline's histogram bucket
        // (8 192 ns wide there), so the histogram alone counts it late
        let mut h = LatencyHistogram::new();
        for ns in [60_000, 9_999_000, 10_500_000, 12_000_000] {
            h.record(ns);
        }
        let f = MeasureFigures::of(&h, 10_000_000, "response");
        assert_eq!(f.misses, 3);
        let exact = ByCause { platform: 1, stack: 0, unexplained: 1 };
        let f = f.with_causes(exact);
        assert_eq!((f.misses, f.by_cause), (2, Some(exact)));
        assert_eq!(f.misses_per_million, 500_000.0);
        assert_eq!(f.latency.count, 4);
    }
}
