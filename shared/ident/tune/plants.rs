//! The robust set: the fitted plant and the plants around it that the tuned gains must also
//! hold on (see [`robust_set`]), and the closed-loop score of a set of gains on each of them.

use std::thread;

use finstack_model::fin_model::FinModel;
use finstack_model::params::{AdrcGains, FinParams, FnSpec};
use finstack_model::sim::{simulate, SimSetup};

use super::{PlantScore, PlantSpread};

/// The label of the fitted plant itself, always first in [`robust_set`].
pub const NOMINAL: &str = "nominal";

/// Time tolerance of the scoring window: a row counts from `t_s ≥ skip_s − 1e-9` on, as the
/// metrics' "after the first second" does (`finstack_model::metrics`).
const WINDOW_EPS_S: f64 = 1e-9;

/// The plants a robust tune scores its gains on, each with a human label, the nominal first:
///
/// - `"nominal"`: `fitted` itself;
/// - with the constants' correlations (`spread.correlations`, as the fit reports them): the
///   five constants moved together along each principal direction of their covariance
///   C = diag(SE)·R·diag(SE), by ±`sigmas`·√λ (labels `"map mode 1 +2σ"`, …, mode 1 the
///   least determined). The fit fixes the map z(u), not each constant (f_θ and f_ψ can be
///   correlated +1.000): moving one constant alone by 2 SE builds a map the data rule out,
///   a plant no fin is, and a tune that must hold on it gives up tracking on the real one
///   (on the device of tests/identify.rs, 8 mm nominal rms against 1.8 mm). A move along a
///   principal direction is a map as far from the fitted one as the data allow. With
///   `spread.map_band` the move also stops where the map z(u) has changed by `sigmas` of its
///   band anywhere over the applied range: the map is nonlinear in the constants, and 2√λ
///   along the least determined direction can change it by millimetres where the band says
///   a tenth;
/// - without correlations, for each of the five model functions whose standard error in
///   `spread` is > 0, in the order f, f_θ, f_ψ, f_s1, f_s2: the function's value moved by
///   +`sigmas`·SE and by −`sigmas`·SE (labels `"f_theta +2σ"`, `"f_theta -2σ"`, …).
///   Either way a move is added to the `offset` of each [`FnSpec`], which for the constant
///   functions the fit writes *is* the value, and for a time-varying function shifts its
///   value by the same amount at every t;
/// - the actuator lag: with τ > 0, `"lag ×0.5"` and `"lag ×2"`; with τ = 0 (the fitted
///   plant is static) one member `"lag = 1 period"` with τ = `period_s`: a static fit cannot
///   rule out a lag shorter than its sampling, and a lag of 0 is the nominal already;
/// - the dead time one sampling period longer: `"delay + 1 period"` (a fitted delay is a
///   whole number of periods, and the true one may sit anywhere in the next).
///
/// With all five standard errors set and τ > 0 that is 1 + 10 + 2 + 1 = 14 plants. Every
/// member keeps the fitted plant's noise and seed, so the members differ only by the moved
/// constant (common random numbers).
pub fn robust_set(fitted: &FinParams, spread: &PlantSpread, period_s: f64) -> Vec<(String, FinParams)> {
    let mut set = vec![(NOMINAL.to_string(), *fitted)];
    if let Some(corr) = spread.correlations {
        set.extend(principal_moves(fitted, spread, &corr));
    } else {
        set.extend(one_at_a_time(fitted, spread));
    }
    set.extend(dynamics_moves(fitted, period_s));
    set
}

/// Each constant alone moved by ±`sigmas`·SE.
fn one_at_a_time(fitted: &FinParams, spread: &PlantSpread) -> Vec<(String, FinParams)> {
    let sigmas = spread.sigmas;
    type Field = fn(&mut FinParams) -> &mut FnSpec;
    let functions: [(&str, f64, Field); 5] = [
        ("f", spread.f_mm, |p| &mut p.f_mm),
        ("f_theta", spread.f_theta_deg, |p| &mut p.f_theta_deg),
        ("f_psi", spread.f_psi_deg, |p| &mut p.f_psi_deg),
        ("f_s1", spread.f_s1_mm, |p| &mut p.f_s1_mm),
        ("f_s2", spread.f_s2_mm, |p| &mut p.f_s2_mm),
    ];
    let mut set = Vec::new();
    for (name, se, field) in functions {
        if !(se > 0.0 && sigmas > 0.0) {
            continue;
        }
        for (sign, label) in [(1.0, "+"), (-1.0, "-")] {
            let mut p = *fitted;
            field(&mut p).offset += sign * sigmas * se;
            set.push((format!("{name} {label}{sigmas}σ"), p));
        }
    }
    set
}

/// The map's constants moved together along each principal direction of their covariance,
/// ±`sigmas`·√λ, the least determined direction first.
fn principal_moves(fitted: &FinParams, spread: &PlantSpread, corr: &[[f64; 5]; 5]) -> Vec<(String, FinParams)> {
    let se = [spread.f_mm, spread.f_theta_deg, spread.f_psi_deg, spread.f_s1_mm, spread.f_s2_mm];
    let cov = nalgebra::Matrix5::from_fn(|i, j| corr[i][j] * se[i] * se[j]);
    let eigen = nalgebra::SymmetricEigen::new(cov);
    let mut modes: Vec<(f64, nalgebra::Vector5<f64>)> =
        (0..5).map(|i| (eigen.eigenvalues[i], eigen.eigenvectors.column(i).into_owned())).collect();
    modes.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut set = Vec::new();
    for (m, (lambda, v)) in modes.iter().enumerate() {
        if !(*lambda > 0.0 && spread.sigmas > 0.0) {
            continue;
        }
        for (sign, label) in [(1.0, "+"), (-1.0, "-")] {
            let moved = |t: f64| {
                let mut p = *fitted;
                for (field, dv) in map_fields(&mut p).into_iter().zip(v.iter()) {
                    field.offset += sign * t * dv;
                }
                p
            };
            let full = spread.sigmas * lambda.sqrt();
            let step = match spread.map_band {
                Some((band_mm, range)) => capped_step(fitted, &moved, full, spread.sigmas * band_mm, range),
                None => full,
            };
            set.push((format!("map mode {} {label}{}σ", m + 1, spread.sigmas), moved(step)));
        }
    }
    set
}

/// The largest step t ≤ `full` along `moved` whose map differs from `fitted`'s by at most
/// `limit_mm` everywhere over `range` (41 points; bisection to 1e-4 of `full`).
fn capped_step(
    fitted: &FinParams,
    moved: &dyn Fn(f64) -> FinParams,
    full: f64,
    limit_mm: f64,
    range: (f64, f64),
) -> f64 {
    let base = FinModel::new(fitted);
    let change = |t: f64| {
        let m = FinModel::new(&moved(t));
        (0..=40)
            .map(|i| range.0 + (range.1 - range.0) * f64::from(i) / 40.0)
            .map(|u| (m.z_mm(u, 0.0) - base.z_mm(u, 0.0)).abs())
            .fold(0.0, f64::max)
    };
    if change(full) <= limit_mm {
        return full;
    }
    let (mut lo, mut hi) = (0.0, full);
    while hi - lo > 1e-4 * full {
        let mid = 0.5 * (lo + hi);
        if change(mid) <= limit_mm {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// The five model functions of `p`, in the order f, f_θ, f_ψ, f_s1, f_s2.
fn map_fields(p: &mut FinParams) -> [&mut FnSpec; 5] {
    let FinParams { f_mm, f_theta_deg, f_psi_deg, f_s1_mm, f_s2_mm, .. } = p;
    [f_mm, f_theta_deg, f_psi_deg, f_s1_mm, f_s2_mm]
}

/// The lag and delay members of the robust set.
fn dynamics_moves(fitted: &FinParams, period_s: f64) -> Vec<(String, FinParams)> {
    let mut set = Vec::new();
    let lag = fitted.actuator_lag_s;
    if lag > 0.0 {
        for (factor, label) in [(0.5, "lag ×0.5"), (2.0, "lag ×2")] {
            set.push((label.to_string(), FinParams { actuator_lag_s: lag * factor, ..*fitted }));
        }
    } else {
        set.push(("lag = 1 period".to_string(), FinParams { actuator_lag_s: period_s, ..*fitted }));
    }
    set.push(("delay + 1 period".to_string(), FinParams { delay_s: fitted.delay_s + period_s, ..*fitted }));
    set
}

/// The closed loop of `setup` with `gains` on `plant`, scored over the rows with
/// `t_s ≥ skip_s`: rms and max of r = z_d − y, and max |ẑ1 − y|. A run in which any command,
/// estimate or measurement turns non-finite is `diverged`, its figures +∞.
pub fn score_one(setup: &SimSetup, gains: &AdrcGains, label: &str, plant: &FinParams, skip_s: f64) -> PlantScore {
    let run = SimSetup { gains: *gains, plant: *plant, ..setup.clone() };
    let rows = simulate(&run, |_, _| {});
    let finite = rows.iter().all(|r| r.u_v.is_finite() && r.z1_hat_mm.is_finite() && r.r_mm.is_finite());
    let (mut sum_sq, mut max, mut observer, mut n) = (0.0, 0.0_f64, 0.0_f64, 0usize);
    for row in rows.iter().filter(|r| r.t_s >= skip_s - WINDOW_EPS_S) {
        sum_sq += row.r_mm * row.r_mm;
        max = max.max(row.r_mm.abs());
        observer = observer.max((row.z1_hat_mm - row.y_mm).abs());
        n += 1;
    }
    let diverged = !finite || n == 0;
    let label = label.to_string();
    if diverged {
        let inf = f64::INFINITY;
        return PlantScore { label, rms_mm: inf, max_mm: inf, observer_max_mm: inf, diverged };
    }
    PlantScore { label, rms_mm: (sum_sq / n as f64).sqrt(), max_mm: max, observer_max_mm: observer, diverged }
}

/// [`score_one`] for each plant, in order, the plants split into `threads` contiguous
/// chunks run side by side (`std::thread::scope`; 1 or fewer: in this thread).
pub fn score_all(
    setup: &SimSetup,
    gains: &AdrcGains,
    plants: &[(String, FinParams)],
    skip_s: f64,
    threads: usize,
) -> Vec<PlantScore> {
    let threads = threads.clamp(1, plants.len().max(1));
    let run = |chunk: &[(String, FinParams)]| -> Vec<PlantScore> {
        chunk.iter().map(|(label, p)| score_one(setup, gains, label, p, skip_s)).collect()
    };
    if threads == 1 {
        return run(plants);
    }
    let chunk_len = plants.len().div_ceil(threads);
    thread::scope(|s| {
        let handles: Vec<_> = plants.chunks(chunk_len).map(|chunk| s.spawn(move || run(chunk))).collect();
        handles.into_iter().flat_map(|h| h.join().expect("a scoring thread panicked")).collect()
    })
}
