//! Identification of the fin model (DESIGN.md §4) from applied voltages and measured positions.
//!
//! [`fit`] identifies the five model functions as constants (f, f_θ, f_ψ, f_s1, f_s2), the
//! actuator lag τ, the measurement dead time d and the noise from one run: the voltages the
//! valves applied from each stamp on and the positions measured, on one clock.
//!
//! # The predictor
//! ŷ(t) = z(u_eff(t − d)), z = [`FinModel::z_mm`](finstack_model::fin_model::FinModel::z_mm)
//! with the five constants. The applied voltage is piecewise constant (each stamp applies its
//! value strictly after its own time, so a sample stamped with a command sees the previous
//! one, as the lockstep emulator does); u_eff follows it through the lag exactly between
//! stamps, `u_eff(t) = u + (u_eff(t₀) − u)·exp(−(t − t₀)/τ)`, starting at rest (u_eff = 0
//! before the first stamp). d is continuous: u_eff is read at t − d itself, so for τ > 0 the
//! residuals are a continuous, piecewise-smooth function of d and LM can move it. When d is a
//! whole number of periods this reproduces the emulator exactly.
//!
//! # The method
//! 1. **Refusals** first ([`FitError`]): no data, a controller that held most of the run, too
//!    few samples, too little excitation (the rules are in [`FitError::NarrowVoltageRange`] and
//!    [`FitError::TooFewVoltageLevels`]). The first `1 − holdout_fraction` of the measured
//!    samples (by time) are fitted; the tail is held out.
//! 2. **Lag and delay profile** on a decimated subset of the fitted samples (every k-th,
//!    ≤ [`FitOptions::stage_samples`]; the lag pass still walks every stamp): for each d of a
//!    grid over [0, delay_max_s] at h/2 (64 intervals when that is coarser) and each τ of a grid
//!    (0, 12 log-spaced from h/5 to lag_max_s, and [`FitOptions::lag_starts_s`]), the best
//!    *smooth* map of u_eff — a degree-16 Chebyshev series in |u| with z's sign structure,
//!    linear least squares — and its residual. Linear in its coefficients, this profile has no
//!    local minima from the five constants' valleys, and for τ = 0 (residuals piecewise
//!    constant in d) a grid is what finds d at all. The delay is a bounded 1-D (with τ, 2-D)
//!    grid search here, and a free LM parameter from then on.
//! 3. **Multistart** on the subset: [`FitOptions::starts`] map points (the paper's constants,
//!    then deterministic scalings of them; f from the measured mean) × the dynamics (the
//!    profile's best (τ, d), then each lag start with the profile's best d at that lag), each
//!    an LM run over all seven parameters. τ is parameterised as ln τ and kept in
//!    [h/50, lag_max_s], d in [0, delay_max_s], by projection. The winner is the converged start
//!    of lowest cost; [`FitReport::same_optimum`] counts the starts that reached its cost.
//! 4. **Polish**: LM from the winner on all fitted samples. A lag below h/10 (no visible
//!    effect at this sampling) is reported as 0, the static model, and the delay then as the
//!    start of its plateau (a whole number of periods when that fits the same).
//! 5. **Uncertainty** at the optimum: cov = σ²·(JᵀJ)⁻¹, σ² = SSE/(n − p), J analytic through
//!    the lag, forward differences of the model for the map, and a central difference of step
//!    h/4 for d. With τ = 0 the delay is only resolved to a stamp interval and its standard
//!    error is reported as h/√12. The static map's band at each u is √(gᵀ·C_map·g), g = ∂z/∂map.
//! 6. **Validation**: the predictor is run over the whole series with the fitted parameters
//!    (the lag state carries into the held-out tail) and the tail's rms is reported.
//!
//! Cost: each LM evaluation is one pass over the stamps (one exponential per distinct
//! interval) and the samples; the residuals and the Jacobian allocate once per evaluation,
//! never per sample.

mod checks;
mod predictor;
mod problem;
mod profile;
mod report;
mod search;
#[cfg(test)]
mod tests;

use finstack_model::params::{FinParams, FnSpec};
use serde::{Deserialize, Serialize};

pub use checks::FitError;

/// What a run recorded, as the fit needs it.
#[derive(Debug, Clone, Default)]
pub struct FitInput {
    /// The voltage applied to the fin from each stamp on: (t_s, u_v), sorted by t_s, signed
    /// (lower − upper channel).
    pub applied: Vec<(f64, f64)>,
    /// The positions measured: (t_s, y_mm), sorted, on the same clock as `applied`.
    pub measured: Vec<(f64, f64)>,
    /// The measured point on the fin, mm from its root, as configured (not fitted).
    pub s_mm: f64,
    /// The rod length L, mm, as configured (not fitted).
    pub l_mm: f64,
    /// The run's period h, s.
    pub period_s: f64,
    /// The valves' voltage limit, V (checked to be positive; the excitation rules are relative
    /// to the voltages and positions the run visited).
    pub u_max_v: f64,
    /// Cycles of the run (for the refusal rule on held cycles).
    pub cycles: u64,
    /// How many of the run's cycles the controller held (no fresh state; the caller counts).
    pub held_cycles: u64,
}

/// How the fit searches and what it refuses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitOptions {
    /// The fraction of the measured samples (the tail, by time) held out for validation.
    pub holdout_fraction: f64,
    /// The largest measurement dead time searched, s.
    pub delay_max_s: f64,
    /// The largest actuator lag allowed, s.
    pub lag_max_s: f64,
    /// How many map start points the multistart uses (each with every lag of `lag_starts_s`).
    pub starts: usize,
    /// The lags each map start point is tried with, s.
    pub lag_starts_s: Vec<f64>,
    /// The most samples the profile and the multistart use (a decimated subset).
    pub stage_samples: usize,
    /// Levenberg–Marquardt's patience in the polish: at most patience·(parameters + 1)
    /// evaluations.
    pub patience: usize,
    /// Its patience in each start of the multistart (a start stuck in a valley stops sooner).
    pub start_patience: usize,
    /// Fewest samples in the fitted part.
    pub min_fit_samples: usize,
    /// Fewest samples in the held-out tail.
    pub min_holdout_samples: usize,
    /// The smallest span of the measured y (its quartiles over the fitted part), mm.
    pub min_position_span_mm: f64,
    /// The smallest span of the applied |u| (its 5 %–95 % time quantiles) as a fraction of its
    /// 95 % quantile.
    pub min_span_fraction: f64,
    /// The fewest distinct |u| levels (bins of 2 % of the 95 % quantile of |u|, each holding
    /// ≥ 1 % of the time).
    pub min_voltage_levels: usize,
    /// Two starts reached the same optimum when their costs agree within this relative tolerance.
    pub same_optimum_rtol: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            holdout_fraction: 0.3,
            delay_max_s: 0.25,
            lag_max_s: 1.0,
            starts: 8,
            lag_starts_s: vec![0.01, 0.05, 0.2],
            stage_samples: 600,
            patience: 100,
            start_patience: 20,
            min_fit_samples: 200,
            min_holdout_samples: 50,
            min_position_span_mm: 10.0,
            min_span_fraction: 0.5,
            min_voltage_levels: 5,
            same_optimum_rtol: 1e-4,
        }
    }
}

/// The fitted plant: §4's model with the five functions as constants.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FittedPlant {
    /// f, mm.
    pub f_mm: f64,
    /// f_θ, deg/V.
    pub f_theta_deg: f64,
    /// f_ψ, deg/V.
    pub f_psi_deg: f64,
    /// f_s1, mm/V.
    pub f_s1_mm: f64,
    /// f_s2, mm/V.
    pub f_s2_mm: f64,
    /// The actuator lag τ, s (0: the static model).
    pub actuator_lag_s: f64,
    /// The measurement dead time d, s (continuous; see [`FittedPlant::delay_for_period_s`]).
    pub delay_s: f64,
    /// The measurement noise's standard deviation, mm (the fit residuals'
    /// √(SSE/(n − p))).
    pub noise_std_mm: f64,
}

impl FittedPlant {
    /// `base` with the five functions replaced by these constants and the lag, the delay and
    /// the noise by these values; the geometry and the seed are kept. The emulator holds the
    /// measurement between its own steps (a delay in ((n−1)h, nh] is n steps), so a fitted
    /// 2.0001·h would be 3 steps there: use [`FittedPlant::delay_for_period_s`] for a twin
    /// run at period h.
    pub fn apply_to(&self, base: &FinParams) -> FinParams {
        FinParams {
            actuator_lag_s: self.actuator_lag_s,
            delay_s: self.delay_s,
            noise_std_mm: self.noise_std_mm,
            f_mm: FnSpec::constant(self.f_mm),
            f_theta_deg: FnSpec::constant(self.f_theta_deg),
            f_psi_deg: FnSpec::constant(self.f_psi_deg),
            f_s1_mm: FnSpec::constant(self.f_s1_mm),
            f_s2_mm: FnSpec::constant(self.f_s2_mm),
            ..*base
        }
    }

    /// The delay rounded to a whole number of periods `period_s` (what an emulator stepping at
    /// that period can represent), s.
    pub fn delay_for_period_s(&self, period_s: f64) -> f64 {
        (self.delay_s / period_s).round().max(0.0) * period_s
    }

    /// The map's constants `[f, f_θ, f_ψ, f_s1, f_s2]`.
    fn map(&self) -> [f64; 5] {
        [self.f_mm, self.f_theta_deg, self.f_psi_deg, self.f_s1_mm, self.f_s2_mm]
    }
}

/// The standard errors of the fitted parameters (`None`: not determined, JᵀJ singular).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct PlantStdErrors {
    /// SE of f, mm.
    pub f_mm: Option<f64>,
    /// SE of f_θ, deg/V.
    pub f_theta_deg: Option<f64>,
    /// SE of f_ψ, deg/V.
    pub f_psi_deg: Option<f64>,
    /// SE of f_s1, mm/V.
    pub f_s1_mm: Option<f64>,
    /// SE of f_s2, mm/V.
    pub f_s2_mm: Option<f64>,
    /// SE of τ, s (`None` when τ is reported as 0).
    pub actuator_lag_s: Option<f64>,
    /// SE of d, s (h/√12 when τ = 0: the delay is then resolved to a stamp interval).
    pub delay_s: Option<f64>,
    /// SE of the noise's standard deviation, σ/√(2(n − p)), mm.
    pub noise_std_mm: Option<f64>,
}

/// The fitted parameters' correlation matrix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Correlations {
    /// The parameters, in the order of `rows` and of each row (the names of [`FittedPlant`]).
    pub names: Vec<String>,
    /// `corr(names[i], names[j]) = rows[i][j]`.
    pub rows: Vec<Vec<f64>>,
}

/// One start of the multistart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StartOutcome {
    /// The start's initial point (`noise_std_mm` is 0 there).
    pub initial: FittedPlant,
    /// Where LM left it (`noise_std_mm`: the rms residual on the subset).
    pub fitted: FittedPlant,
    /// ½·SSE on the subset at the end, mm².
    pub final_cost: f64,
    /// The rms residual on the subset at the end, mm.
    pub final_rms_mm: f64,
    /// Whether LM stopped on a convergence criterion.
    pub converged: bool,
    /// LM's termination reason.
    pub termination: String,
    /// The residual evaluations LM made.
    pub evaluations: usize,
}

/// One point of the fitted static map z(u).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StaticMapPoint {
    /// The input, V.
    pub u_v: f64,
    /// z(u) with the fitted constants, mm.
    pub z_mm: f64,
    /// Its standard deviation from the constants' covariance, mm.
    pub std_mm: Option<f64>,
}

/// One point of the lag and delay profile: at this delay, the best lag of the grid and the
/// rms residual of the best smooth map there (see the module doc, step 2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DelayPoint {
    /// The delay held, s.
    pub delay_s: f64,
    /// The lag of the grid with the smallest residual at this delay, s.
    pub lag_s: f64,
    /// That residual's rms on the subset, mm.
    pub rms_mm: f64,
}

/// A time series point: (t_s, measured y_mm, predicted ŷ_mm).
pub type PredictionPoint = (f64, f64, f64);

/// What [`fit`] found, for `fit.json` and its figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// The fitted plant.
    pub plant: FittedPlant,
    /// Its standard errors.
    pub std_errors: PlantStdErrors,
    /// Its parameters' correlations.
    pub correlations: Correlations,
    /// Every start of the multistart, in order.
    pub starts: Vec<StartOutcome>,
    /// The index in `starts` of the winner (before the polish on all samples).
    pub winning_start: usize,
    /// How many converged starts reached the winner's cost within `same_optimum_rtol`
    /// (the winner included).
    pub same_optimum: usize,
    /// The lag and delay profile, sorted by delay.
    pub delay_profile: Vec<DelayPoint>,
    /// The samples the profile and the multistart used.
    pub n_stage: usize,
    /// The rms residual over the fitted part, mm.
    pub rms_fit_mm: f64,
    /// The rms residual over the held-out tail, mm.
    pub rms_holdout_mm: f64,
    /// Samples fitted.
    pub n_fit: usize,
    /// Samples held out.
    pub n_holdout: usize,
    /// min and max of |u| applied over the fitted part, V.
    pub applied_u_range_v: (f64, f64),
    /// min and max of the signed u applied over the fitted part, V.
    pub applied_u_signed_range_v: (f64, f64),
    /// The fitted z(u) at 101 points over the signed applied range, with its band.
    pub static_map: Vec<StaticMapPoint>,
    /// The largest band of `static_map`: how well the map itself is determined, mm.
    pub map_std_mm: Option<f64>,
    /// One sentence per poorly determined parameter (relative SE > 25 % or |corr| > 0.95).
    pub poorly_determined: Vec<String>,
    /// The held-out tail: (t_s, measured, predicted).
    pub holdout_prediction: Vec<PredictionPoint>,
    /// The fitted part, decimated to ≤ 5000 points: (t_s, measured, predicted).
    pub fit_prediction: Vec<PredictionPoint>,
}

/// Identifies the fin model from `input` (see the module doc for the method); `progress`
/// hears a line per stage. Refuses (never a report) when the data cannot identify the model.
pub fn fit(input: &FitInput, opts: &FitOptions, mut progress: impl FnMut(&str)) -> Result<FitReport, FitError> {
    let data = checks::prepare(input, opts)?;
    progress(&format!(
        "fitting {} samples, holding out {}; |u| applied {:.2}–{:.2} V",
        data.n_fit,
        data.times.len() - data.n_fit,
        data.abs_range.0,
        data.abs_range.1
    ));
    let found = search::run(&data, opts, &mut progress)?;
    progress("computing the covariance and the held-out prediction");
    Ok(report::build(&data, opts, found))
}

/// The predictor with `fitted`'s parameters: ŷ(t) = z(u_eff(t − d)) at each of `times`, for
/// the voltages `applied` ((t_s, u_v), sorted; at rest before the first) at geometry
/// (`s_mm`, `l_mm`). `times` may be in any order.
pub fn predict(fitted: &FittedPlant, s_mm: f64, l_mm: f64, applied: &[(f64, f64)], times: &[f64]) -> Vec<f64> {
    let model = predictor::model(s_mm, l_mm, &fitted.map());
    let mut trace = predictor::Trace::default();
    let sorted = times.windows(2).all(|w| w[0] <= w[1]);
    if sorted {
        predictor::effective_input(applied, times, fitted.actuator_lag_s, fitted.delay_s, &mut trace);
        return trace.u.iter().map(|&u| model.z_mm(u, 0.0)).collect();
    }
    let mut order: Vec<usize> = (0..times.len()).collect();
    order.sort_by(|&a, &b| times[a].total_cmp(&times[b]));
    let sorted_times: Vec<f64> = order.iter().map(|&i| times[i]).collect();
    predictor::effective_input(applied, &sorted_times, fitted.actuator_lag_s, fitted.delay_s, &mut trace);
    let mut out = vec![0.0; times.len()];
    for (k, &i) in order.iter().enumerate() {
        out[i] = model.z_mm(trace.u[k], 0.0);
    }
    out
}

/// The effective input u_eff(t − d) the fitted plant's map sees at each of the sorted
/// `times`, for the voltages `applied`: the x of each measurement on the static map, V.
pub fn effective_inputs(fitted: &FittedPlant, applied: &[(f64, f64)], times: &[f64]) -> Vec<f64> {
    let mut trace = predictor::Trace::default();
    predictor::effective_input(applied, times, fitted.actuator_lag_s, fitted.delay_s, &mut trace);
    trace.u
}
