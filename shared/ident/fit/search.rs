//! The search: the lag and delay profile and the multistart on a decimated subset, then the polish of
//! the winner on all fitted samples (the module doc of [`super`] gives the method).

use super::checks::{FitError, Prepared};
use super::problem::{solve, Bounds, Samples, Solved, Q};
use super::profile::{self, LagDelay};
use super::{DelayPoint, FitOptions, FittedPlant, StartOutcome};

/// The paper's first scenario's constants (DESIGN.md §4): `[f, f_θ, f_ψ, f_s1, f_s2]`.
pub(super) fn paper_map() -> [f64; 5] {
    use std::f64::consts::PI;
    let s = (0.4 * PI).sin();
    [4.0 * (0.8 * PI).cos(), 40.0 * s, -20.0 * s, -3.5 * s, -3.5 * s]
}

/// Multipliers of the paper's `[f_θ, f_ψ, f_s1, f_s2]` for the first map starts (start 0 is
/// the paper itself); further starts draw multipliers in [0.4, 1.6] from a fixed sequence.
const SCALES: [[f64; 4]; 8] = [
    [1.0, 1.0, 1.0, 1.0],
    [0.75, 1.25, 0.6, 1.2],
    [1.25, 0.75, 1.4, 0.8],
    [0.6, 0.6, 0.6, 0.6],
    [1.4, 1.4, 1.4, 1.4],
    [1.0, 0.5, 1.5, 0.5],
    [0.85, 1.5, 0.5, 1.5],
    [1.15, 0.3, 1.0, 1.0],
];

/// A lag below this fraction of the period has no visible effect at this sampling
/// (exp(−10) of a step left after one period) and is reported as 0.
const STATIC_LAG_PERIODS: f64 = 0.1;

/// What the search found.
#[derive(Debug, Clone)]
pub(super) struct Found {
    /// Every start's outcome.
    pub starts: Vec<StartOutcome>,
    /// The winner's index.
    pub winning_start: usize,
    /// Starts at the winner's cost.
    pub same_optimum: usize,
    /// The delay scan's profile.
    pub delay_profile: Vec<DelayPoint>,
    /// Samples in the subset.
    pub n_stage: usize,
    /// The polished optimum on all fitted samples.
    pub polished: Solved,
    /// Whether τ is reported as 0.
    pub static_lag: bool,
    /// The bounds used.
    pub bounds: Bounds,
}

/// The j-th map start: the paper's constants scaled; f from the paper (start 0) or the
/// measured mean (the others).
fn map_start(j: usize, y_mean: f64) -> [f64; 5] {
    let p = paper_map();
    let m = if j < SCALES.len() {
        SCALES[j]
    } else {
        let mut state = (j as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut next = || {
            state ^= state >> 31;
            state = state.wrapping_mul(0xBF58_476D_1CE4_E5B9);
            state ^= state >> 29;
            0.4 + 1.2 * ((state >> 11) as f64 / (1u64 << 53) as f64)
        };
        [next(), next(), next(), next()]
    };
    let f = if j == 0 { p[0] } else { y_mean };
    [f, p[1] * m[0], p[2] * m[1], p[3] * m[2], p[4] * m[3]]
}

/// A fitted plant from `[f, f_θ, f_ψ, f_s1, f_s2, ln τ, d]`.
pub(super) fn plant_of(x: &[f64; 7], noise_std_mm: f64) -> FittedPlant {
    FittedPlant {
        f_mm: x[0],
        f_theta_deg: x[1],
        f_psi_deg: x[2],
        f_s1_mm: x[3],
        f_s2_mm: x[4],
        actuator_lag_s: x[Q].exp(),
        delay_s: x[6],
        noise_std_mm,
    }
}

/// Runs the lag and delay profile, the multistart and the polish.
pub(super) fn run(data: &Prepared, opts: &FitOptions, progress: &mut dyn FnMut(&str)) -> Result<Found, FitError> {
    let n_fit = data.n_fit;
    let stride = n_fit.div_ceil(opts.stage_samples).max(1);
    let sub_t: Vec<f64> = data.times[..n_fit].iter().step_by(stride).copied().collect();
    let sub_y: Vec<f64> = data.y[..n_fit].iter().step_by(stride).copied().collect();
    let geometry = |times, y| Samples { applied: &data.applied, times, y, s_mm: data.s_mm, l_mm: data.l_mm };
    let sub = geometry(&sub_t, &sub_y);
    let full = geometry(&data.times[..n_fit], &data.y[..n_fit]);
    let q_max = opts.lag_max_s.ln();
    let bounds = Bounds { q_min: (data.period_s / 50.0).ln().min(q_max), q_max, d_max: opts.delay_max_s };
    let y_mean = sub_y.iter().sum::<f64>() / sub_y.len() as f64;
    let delays = profile::delay_grid(opts.delay_max_s, data.period_s);
    let lags = profile::lag_grid(opts.lag_max_s, data.period_s, &opts.lag_starts_s);
    progress(&format!(
        "lag and delay profile: {} delays × {} lags on {} samples",
        delays.len(),
        lags.len(),
        sub_y.len()
    ));
    let located = profile::scan(sub, data.abs_range.1, &delays, &lags);
    let (d, lag, rms) = located.best();
    progress(&format!("profile: best delay {d:.4} s, lag {lag:.4} s (smooth map rms {rms:.4} mm)"));
    let (starts, solved) = multistart(sub, bounds, &located, opts, y_mean, progress);
    let Some(winning_start) =
        (0..solved.len()).filter(|&i| solved[i].converged).min_by(|&a, &b| solved[a].cost.total_cmp(&solved[b].cost))
    else {
        let detail = format!(
            "none of the {} starts converged (the last ended {})",
            solved.len(),
            solved[solved.len() - 1].termination
        );
        return Err(FitError::NotConverged { detail });
    };
    let best = solved[winning_start].cost;
    let tol = opts.same_optimum_rtol * best + 1e-10 * sub_y.len() as f64;
    let same_optimum = solved.iter().filter(|s| s.converged && s.cost <= best + tol).count();
    progress(&format!(
        "start {}/{} won ({same_optimum} reached its cost); polishing on all {n_fit} samples",
        winning_start + 1,
        solved.len()
    ));
    let polished = solve(full, bounds, &solved[winning_start].x, None, opts.patience);
    if !polished.cost.is_finite() {
        let detail = format!("the polished residual is not finite ({})", polished.termination);
        return Err(FitError::NotConverged { detail });
    }
    let static_lag = polished.x[Q].exp() < STATIC_LAG_PERIODS * data.period_s;
    Ok(Found {
        starts,
        winning_start,
        same_optimum,
        delay_profile: located.curve(),
        n_stage: sub_y.len(),
        polished,
        static_lag,
        bounds,
    })
}

/// The multistart: every map start with the profile's best (lag, delay), then with every lag
/// of `lag_starts_s` and the profile's best delay at that lag; d and τ free.
fn multistart(
    sub: Samples<'_>,
    bounds: Bounds,
    located: &LagDelay,
    opts: &FitOptions,
    y_mean: f64,
    progress: &mut dyn FnMut(&str),
) -> (Vec<StartOutcome>, Vec<Solved>) {
    let m = sub.y.len() as f64;
    let (d_best, lag_best, _) = located.best();
    let extra = located.lags.len() - opts.lag_starts_s.len();
    let dynamics: Vec<(f64, f64)> = std::iter::once((lag_best, d_best))
        .chain((extra..located.lags.len()).map(|k| (located.lags[k], located.best_delay_at(k).0)))
        .collect();
    let total = opts.starts * dynamics.len();
    let (mut outcomes, mut solved) = (Vec::with_capacity(total), Vec::with_capacity(total));
    for j in 0..opts.starts {
        let map = map_start(j, y_mean);
        for &(lag, delay) in &dynamics {
            let q = lag.ln().clamp(bounds.q_min, bounds.q_max);
            let x0 = [map[0], map[1], map[2], map[3], map[4], q, delay];
            let s = solve(sub, bounds, &x0, None, opts.start_patience);
            let rms = (2.0 * s.cost / m).sqrt();
            progress(&format!(
                "start {}/{total}: rms {rms:.4} mm, {} ({} evaluations)",
                outcomes.len() + 1,
                s.termination,
                s.evaluations
            ));
            outcomes.push(StartOutcome {
                initial: plant_of(&x0, 0.0),
                fitted: plant_of(&s.x, rms),
                final_cost: s.cost,
                final_rms_mm: rms,
                converged: s.converged,
                termination: s.termination.clone(),
                evaluations: s.evaluations,
            });
            solved.push(s);
        }
    }
    (outcomes, solved)
}
