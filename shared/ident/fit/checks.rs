//! The fit's refusals: what a recording must hold before the model is fitted to it, and the
//! recording prepared for the search (on a clock starting at its first stamp, split into the
//! fitted part and the held-out tail).

use super::{FitInput, FitOptions};

/// The run to make instead, named by every refusal.
const RUN_INSTEAD: &str = "run config/identify.toml (a 40 s chirp) on the rig and fit that run";

/// Why [`fit`](super::fit) refused: the data cannot identify the model, or the fit failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// No applied voltages were recorded.
    #[error(
        "The run recorded no applied voltages (no valve samples), so there is nothing to relate the \
         fin's positions to; check that the valve driver runs and the recording keeps its samples, \
         then {RUN_INSTEAD}."
    )]
    NoAppliedVoltages,
    /// No measured positions were recorded.
    #[error(
        "The run recorded no measured positions (the hardware's states are missing), so the fin's \
         response is unknown; check that fin-hw publishes states and the recording keeps them, \
         then {RUN_INSTEAD}."
    )]
    NoMeasuredStates,
    /// The input cannot be fitted as given (non-finite, unsorted, a bad geometry or period).
    #[error("The recording cannot be fitted as given: {what}; fix the export, or {RUN_INSTEAD}.")]
    BadInput {
        /// What is wrong.
        what: String,
    },
    /// The options are out of range.
    #[error("The fit's options are out of range: {what}; use the defaults (FitOptions::default()).")]
    BadOptions {
        /// What is wrong.
        what: String,
    },
    /// The controller held more than half of the run's cycles.
    #[error(
        "The controller held {held} of the run's {cycles} cycles (no fresh state), more than half, so \
         the positions recorded do not show the fin answering the voltages applied; fix the state \
         path (sensor, fin-hw, its bus), then {RUN_INSTEAD}."
    )]
    ControllerHeld {
        /// Held cycles.
        held: u64,
        /// All cycles.
        cycles: u64,
    },
    /// Too few samples in the fitted part or in the held-out tail.
    #[error(
        "The run has too few measured samples: {n_fit} to fit (at least {min_fit} needed) and {n_holdout} \
         to hold out for validation (at least {min_holdout}); a longer run is needed: {RUN_INSTEAD}."
    )]
    TooFewSamples {
        /// Samples in the fitted part.
        n_fit: usize,
        /// Samples in the held-out tail.
        n_holdout: usize,
        /// The fewest to fit.
        min_fit: usize,
        /// The fewest to hold out.
        min_holdout: usize,
    },
    /// The fin hardly moved. The rule: the quartiles of the measured y over the fitted part
    /// must lie at least `min_position_span_mm` apart; the map is seen only over the positions
    /// the fin visited.
    #[error(
        "Not enough excitation: over the fitted part the fin spent half of the time between {lo_mm:.2} \
         and {hi_mm:.2} mm (at least {need_mm} mm apart needed), so the applied |u| stayed near one \
         voltage; a run that holds one reference (a flat setpoint or one step) shows z(u) at that point \
         only, not the map; {RUN_INSTEAD}."
    )]
    NarrowPositionRange {
        /// The 5 % quantile of y, mm.
        lo_mm: f64,
        /// The 95 % quantile of y, mm.
        hi_mm: f64,
        /// The span needed, mm.
        need_mm: f64,
    },
    /// The applied |u| covers too narrow a range. The rule: the 5 % and 95 % quantiles of |u|
    /// over the fitted part, weighted by the time each stamp held, must lie at least
    /// `min_span_fraction` of the 95 % quantile apart: the map is seen from near rest to the
    /// voltages the run used, not around one operating point (a transient to the limit does
    /// not count). Relative to the voltages used, not to `u_max_v`: a fin whose whole travel
    /// takes 1 V of a 10 V valve is identified over that volt.
    #[error(
        "Not enough excitation: over the fitted part the applied |u| spent 90 % of the time between \
         {lo_v:.3} and {hi_v:.3} V, a span of {span_v:.3} V where at least {need_v:.3} V is needed; a \
         run that holds one reference (a flat setpoint or one step) settles to one voltage and shows \
         z(u) at that point only, not the map; {RUN_INSTEAD}."
    )]
    NarrowVoltageRange {
        /// The 5 % quantile of |u|, V.
        lo_v: f64,
        /// The 95 % quantile of |u|, V.
        hi_v: f64,
        /// `hi_v − lo_v`, V.
        span_v: f64,
        /// The span needed, V.
        need_v: f64,
    },
    /// Too few distinct |u| levels. The rule: bins of |u| 2 % of its 95 % quantile wide, each holding
    /// ≥ 1 % of the fitted time, must number at least `min_voltage_levels` (the map has five
    /// constants: f from the sign, four from the magnitudes).
    #[error(
        "Not enough excitation: the applied |u| held only {levels} distinct levels over the fitted part \
         (at least {need} needed for the map's five constants), as a square wave or a few steps do; \
         a sweep through the whole range is needed: {RUN_INSTEAD}."
    )]
    TooFewVoltageLevels {
        /// Levels found.
        levels: usize,
        /// Levels needed.
        need: usize,
    },
    /// No start of the multistart converged, or the polished fit is not finite.
    #[error(
        "The fit did not converge ({detail}), so no model is reported; the recording may not follow \
         the model at all (a wrong sign convention, a wrong clock between valves and positions, \
         saturation); check the recording's channels and clocks, then {RUN_INSTEAD}."
    )]
    NotConverged {
        /// What failed.
        detail: String,
    },
}

/// The recording, checked and prepared for the search.
#[derive(Debug, Clone)]
pub(super) struct Prepared {
    /// The clock's origin (the first stamp's or sample's time), s; the fields below are
    /// relative to it.
    pub origin: f64,
    /// The stamps, shifted.
    pub applied: Vec<(f64, f64)>,
    /// All measurement times, shifted.
    pub times: Vec<f64>,
    /// All measured positions.
    pub y: Vec<f64>,
    /// Samples in the fitted part (the first n_fit).
    pub n_fit: usize,
    /// Geometry.
    pub s_mm: f64,
    /// Geometry.
    pub l_mm: f64,
    /// Period, s.
    pub period_s: f64,
    /// min, max |u| over the fitted part, V.
    pub abs_range: (f64, f64),
    /// min, max signed u over the fitted part, V.
    pub signed_range: (f64, f64),
}

/// Checks `input` and `opts` against every refusal rule and prepares the data.
pub(super) fn prepare(input: &FitInput, opts: &FitOptions) -> Result<Prepared, FitError> {
    check_options(opts)?;
    if input.applied.is_empty() {
        return Err(FitError::NoAppliedVoltages);
    }
    if input.measured.is_empty() {
        return Err(FitError::NoMeasuredStates);
    }
    check_input(input)?;
    if input.held_cycles.saturating_mul(2) > input.cycles {
        return Err(FitError::ControllerHeld { held: input.held_cycles, cycles: input.cycles });
    }
    let n = input.measured.len();
    let n_fit = ((1.0 - opts.holdout_fraction) * n as f64).round() as usize;
    let n_holdout = n - n_fit;
    // At least the parameters' count + 3 to fit and one to hold out, whatever the options say.
    let (min_fit, min_holdout) = (opts.min_fit_samples.max(10), opts.min_holdout_samples.max(1));
    if n_fit < min_fit || n_holdout < min_holdout {
        return Err(FitError::TooFewSamples { n_fit, n_holdout, min_fit, min_holdout });
    }
    let origin = input.applied[0].0.min(input.measured[0].0);
    let applied: Vec<(f64, f64)> = input.applied.iter().map(|&(t, u)| (t - origin, u)).collect();
    let times: Vec<f64> = input.measured.iter().map(|&(t, _)| t - origin).collect();
    let y: Vec<f64> = input.measured.iter().map(|&(_, y)| y).collect();
    check_positions(&y[..n_fit], opts)?;
    let held = held_levels(&applied, times[0], times[n_fit - 1]);
    check_excitation(&held, opts)?;
    let abs_range =
        held.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), h| (a.min(h.u.abs()), b.max(h.u.abs())));
    let signed_range = held.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), h| (a.min(h.u), b.max(h.u)));
    Ok(Prepared {
        origin,
        applied,
        times,
        y,
        n_fit,
        s_mm: input.s_mm,
        l_mm: input.l_mm,
        period_s: input.period_s,
        abs_range,
        signed_range,
    })
}

fn check_options(o: &FitOptions) -> Result<(), FitError> {
    let bad = |what: &str| Err(FitError::BadOptions { what: what.to_string() });
    if !(o.holdout_fraction > 0.0 && o.holdout_fraction < 1.0) {
        return bad("holdout_fraction must lie in (0, 1)");
    }
    if !(o.delay_max_s >= 0.0 && o.delay_max_s.is_finite()) {
        return bad("delay_max_s must be finite and ≥ 0");
    }
    if !(o.lag_max_s > 0.0 && o.lag_max_s.is_finite()) {
        return bad("lag_max_s must be finite and > 0");
    }
    if o.starts == 0 || o.lag_starts_s.is_empty() || o.lag_starts_s.iter().any(|l| l.is_nan() || *l <= 0.0) {
        return bad("starts must be ≥ 1 and lag_starts_s a non-empty list of lags > 0");
    }
    if o.stage_samples < 10 || o.patience == 0 || o.start_patience == 0 {
        return bad("stage_samples must be ≥ 10, patience and start_patience ≥ 1");
    }
    if [o.min_span_fraction, o.same_optimum_rtol].iter().any(|v| v.is_nan() || *v < 0.0) {
        return bad("min_span_fraction and same_optimum_rtol must be ≥ 0");
    }
    Ok(())
}

fn check_input(input: &FitInput) -> Result<(), FitError> {
    let bad = |what: String| Err(FitError::BadInput { what });
    for (name, v) in
        [("s_mm", input.s_mm), ("l_mm", input.l_mm), ("period_s", input.period_s), ("u_max_v", input.u_max_v)]
    {
        if !(v > 0.0 && v.is_finite()) {
            return bad(format!("{name} = {v} (must be finite and > 0)"));
        }
    }
    for (name, series) in [("applied", &input.applied), ("measured", &input.measured)] {
        if let Some(k) = series.iter().position(|(t, v)| !t.is_finite() || !v.is_finite()) {
            return bad(format!("{name} sample {k} is not finite ({:?})", series[k]));
        }
        if let Some(k) = series.windows(2).position(|w| w[1].0 < w[0].0) {
            return bad(format!(
                "{name} is not sorted by time (sample {} at {} s follows {} s)",
                k + 1,
                series[k + 1].0,
                series[k].0
            ));
        }
    }
    Ok(())
}

/// One applied voltage and how long it held within the fitted window.
#[derive(Debug, Clone, Copy)]
pub(super) struct Held {
    /// The voltage, V.
    pub u: f64,
    /// The time it held within the window, s.
    pub dt: f64,
}

/// The voltages in effect over [t_a, t_b], each with its time there (stamps holding no time,
/// e.g. before the window or superseded at once, are left out; so is the rest before the
/// first stamp).
fn held_levels(applied: &[(f64, f64)], t_a: f64, t_b: f64) -> Vec<Held> {
    let mut out = Vec::new();
    for (j, &(t, u)) in applied.iter().enumerate() {
        let end = applied.get(j + 1).map_or(t_b, |next| next.0).min(t_b);
        let dt = end - t.max(t_a);
        if dt > 0.0 {
            out.push(Held { u, dt });
        }
    }
    if out.is_empty() {
        // One stamp at (or after) the window's end: it is all the window shows.
        let last = applied.iter().rev().find(|(t, _)| *t <= t_b).unwrap_or(&applied[0]);
        out.push(Held { u: last.1, dt: 1.0 });
    }
    out
}

/// The position rule: the measured y's quartiles over the fitted part at least
/// `min_position_span_mm` apart (quartiles, so that the transient of a single step, a few
/// tenths of a second of the run, does not count as excitation).
fn check_positions(y: &[f64], opts: &FitOptions) -> Result<(), FitError> {
    let mut sorted: Vec<f64> = y.to_vec();
    sorted.sort_by(f64::total_cmp);
    let at = |q: f64| sorted[((q * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1)];
    let (lo_mm, hi_mm) = (at(0.25), at(0.75));
    if hi_mm - lo_mm < opts.min_position_span_mm {
        return Err(FitError::NarrowPositionRange { lo_mm, hi_mm, need_mm: opts.min_position_span_mm });
    }
    Ok(())
}

/// The excitation rules: the |u| span between its 5 % and 95 % time quantiles, then the
/// number of distinct levels.
fn check_excitation(held: &[Held], opts: &FitOptions) -> Result<(), FitError> {
    let mut by_abs: Vec<(f64, f64)> = held.iter().map(|h| (h.u.abs(), h.dt)).collect();
    by_abs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = by_abs.iter().map(|p| p.1).sum();
    let quantile = |q: f64| -> f64 {
        let mut acc = 0.0;
        for &(a, w) in &by_abs {
            acc += w;
            if acc >= q * total {
                return a;
            }
        }
        by_abs.last().map_or(0.0, |p| p.0)
    };
    let (lo_v, hi_v) = (quantile(0.05), quantile(0.95));
    let need_v = opts.min_span_fraction * hi_v;
    if hi_v <= 0.0 || hi_v - lo_v < need_v {
        return Err(FitError::NarrowVoltageRange { lo_v, hi_v, span_v: hi_v - lo_v, need_v });
    }
    let bin = 0.02 * hi_v;
    let mut levels = 0usize;
    let mut k = 0usize;
    while k < by_abs.len() {
        let b = (by_abs[k].0 / bin).floor();
        let mut share = 0.0;
        while k < by_abs.len() && (by_abs[k].0 / bin).floor() == b {
            share += by_abs[k].1;
            k += 1;
        }
        if share >= 0.01 * total {
            levels += 1;
        }
    }
    if levels < opts.min_voltage_levels {
        return Err(FitError::TooFewVoltageLevels { levels, need: opts.min_voltage_levels });
    }
    Ok(())
}
