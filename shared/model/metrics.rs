//! Tracking figures of a trajectory (DESIGN.md §5–6): the paper's claims are stated in them.
//!
//! - sine: max and RMS of |r| after the first second (paper: |r| < 5 mm);
//! - step: per step, the response time (the last exit from a ±5 % band of the step size,
//!   measured from the step's command time), the overshoot past the target and the
//!   steady-state error at the step's last sample (paper: response < 0.5 s, little overshoot,
//!   steady-state error → 0).

use serde::{Deserialize, Serialize};

use crate::cycle::TrajectoryRow;
use crate::params::STEP_TIME_EPS_S;
use crate::reference::Step;

/// Start of the window the paper's "after the first second" claims are evaluated over.
pub const SETTLE_TIME_S: f64 = 1.0;

/// Half-width of the response-time band as a fraction of the step size.
pub const RESPONSE_BAND_FRACTION: f64 = 0.05;

/// Figures for one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepFigures {
    /// When the step was commanded, s.
    pub t_s: f64,
    /// Its target, mm.
    pub target_mm: f64,
    /// Time from `t_s` until the output entered the ±5 % band for good, s; `None` if it was
    /// still outside at the step's end.
    pub response_time_s: Option<f64>,
    /// Largest excursion past the target in the step's direction, mm (≥ 0).
    pub overshoot_mm: f64,
    /// |y − target| at the step's last sample, mm.
    pub steady_state_error_mm: f64,
}

/// The `tracking` object of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingFigures {
    /// max |r| over t ≥ 1 s, mm.
    pub max_abs_error_after_1s_mm: f64,
    /// RMS of r over t ≥ 1 s, mm.
    pub rms_error_after_1s_mm: f64,
    /// max |ẑ1 − y| over t ≥ 1 s, mm: how closely the observer follows the output.
    pub max_abs_observer_error_after_1s_mm: f64,
    /// Per-step figures (step references only).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub steps: Vec<StepFigures>,
    /// Cycles over t ≥ 1 s that had a measurement (not held, a finite r): the three figures
    /// above are taken over these.
    #[serde(default)]
    pub measured_cycles_after_1s: u64,
    /// Cycles over t ≥ 1 s; 0 means a run shorter than 1 s (absent in summaries of older
    /// versions).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub cycles_after_1s: Option<u64>,
}

impl TrackingFigures {
    /// Whether the figures after 1 s rest on no measured cycle at all (a run shorter than
    /// 1 s, or one held throughout).
    pub fn no_data_after_1s(&self) -> bool {
        self.cycles_after_1s.is_some() && self.measured_cycles_after_1s == 0
    }

    /// Computes the figures of `rows` (in k order) for the given steps (empty for a sine).
    pub fn compute(rows: &[TrajectoryRow], steps: &[Step]) -> Self {
        Self::compute_measured(rows, steps, |_| true)
    }

    /// Like [`TrackingFigures::compute`], with the sine figures taken only over the cycles
    /// that had a measurement: `measured(row)` (for a run: not held, see the controller's
    /// HOLD flag) and a finite r. A held cycle repeats its last, stale y, so its r says how
    /// far the reference moved while nobody measured, not how well the fin tracked.
    pub fn compute_measured(rows: &[TrajectoryRow], steps: &[Step], measured: impl Fn(&TrajectoryRow) -> bool) -> Self {
        let window = rows.iter().filter(|r| r.t_s >= SETTLE_TIME_S - STEP_TIME_EPS_S);
        let cycles_after_1s = window.clone().count() as u64;
        let late: Vec<&TrajectoryRow> =
            window.filter(|r| measured(r) && r.r_mm.is_finite() && r.y_mm.is_finite()).collect();
        let max_abs = late.iter().map(|r| r.r_mm.abs()).fold(0.0, f64::max);
        let rms = if late.is_empty() {
            0.0
        } else {
            (late.iter().map(|r| r.r_mm * r.r_mm).sum::<f64>() / late.len() as f64).sqrt()
        };
        let obs = late.iter().map(|r| (r.z1_hat_mm - r.y_mm).abs()).fold(0.0, f64::max);
        let steps = steps
            .iter()
            .enumerate()
            .filter_map(|(i, step)| {
                let end = steps.get(i + 1).map_or(f64::INFINITY, |s| s.t_s);
                let window: Vec<&TrajectoryRow> = rows
                    .iter()
                    .filter(|r| r.t_s >= step.t_s - STEP_TIME_EPS_S && r.t_s < end - STEP_TIME_EPS_S)
                    .collect();
                step_figures(step, &window)
            })
            .collect();
        Self {
            max_abs_error_after_1s_mm: max_abs,
            rms_error_after_1s_mm: rms,
            max_abs_observer_error_after_1s_mm: obs,
            steps,
            measured_cycles_after_1s: late.len() as u64,
            cycles_after_1s: Some(cycles_after_1s),
        }
    }
}

fn step_figures(step: &Step, window: &[&TrajectoryRow]) -> Option<StepFigures> {
    let first = window.first()?;
    let last = window.last()?;
    let y0 = first.y_mm;
    let band = RESPONSE_BAND_FRACTION * (step.target_mm - y0).abs();
    let direction = if step.target_mm >= y0 { 1.0 } else { -1.0 };
    let outside = |r: &&TrajectoryRow| (r.y_mm - step.target_mm).abs() > band;
    let response_time_s = match window.iter().rposition(outside) {
        None => Some(0.0),
        Some(j) if j + 1 < window.len() => Some(window[j + 1].t_s - step.t_s),
        Some(_) => None,
    };
    let overshoot_mm = window.iter().map(|r| direction * (r.y_mm - step.target_mm)).fold(0.0, f64::max);
    Some(StepFigures {
        t_s: step.t_s,
        target_mm: step.target_mm,
        response_time_s,
        overshoot_mm,
        steady_state_error_mm: (last.y_mm - step.target_mm).abs(),
    })
}
