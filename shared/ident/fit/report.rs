//! The report at the optimum: the covariance from the Jacobian, the static map and its band,
//! what is poorly determined, and the predictions over the fitted part and the held-out tail.

use nalgebra::DMatrix;

use super::checks::Prepared;
use super::predictor::{effective_input, MapDerivatives, Trace};
use super::search::{plant_of, Found};
use super::{Correlations, FitOptions, FitReport, FittedPlant, PlantStdErrors, PredictionPoint, StaticMapPoint};

/// The parameters' names, in the order of `[f, f_θ, f_ψ, f_s1, f_s2, τ, d]`.
const NAMES: [&str; 7] = ["f_mm", "f_theta_deg", "f_psi_deg", "f_s1_mm", "f_s2_mm", "actuator_lag_s", "delay_s"];
/// Their units, for the sentences.
const UNITS: [&str; 7] = ["mm", "deg/V", "deg/V", "mm/V", "mm/V", "s", "s"];
/// A relative standard error above this marks a parameter poorly determined.
const REL_SE_MAX: f64 = 0.25;
/// A correlation above this (in magnitude) marks a pair poorly determined.
const CORR_MAX: f64 = 0.95;
/// Points of the static map.
const MAP_POINTS: usize = 101;
/// Most points of the fitted part's prediction.
const FIT_PREDICTION_POINTS: usize = 5000;

/// The covariance of the parameters it covers (indices into [`NAMES`]).
struct Covariance {
    params: Vec<usize>,
    /// cov over `params`, or `None` when JᵀJ is singular.
    cov: Option<DMatrix<f64>>,
}

impl Covariance {
    fn se(&self, k: usize) -> Option<f64> {
        let i = self.params.iter().position(|&p| p == k)?;
        self.cov.as_ref().map(|c| c[(i, i)].max(0.0).sqrt())
    }
}

/// Builds the report from the search's optimum.
pub(super) fn build(data: &Prepared, opts: &FitOptions, found: Found) -> FitReport {
    let x = found.polished.x;
    let mut plant = plant_of(&x, 0.0);
    let derivs = MapDerivatives::new(data.s_mm, data.l_mm, &x[..5]);
    if found.static_lag {
        plant.actuator_lag_s = 0.0;
        plant.delay_s = plateau_start(data, &derivs, plant.delay_s);
    }
    let n_fit = data.n_fit;
    let mut trace = Trace::default();
    effective_input(&data.applied, &data.times, plant.actuator_lag_s, plant.delay_s, &mut trace);
    let predicted: Vec<f64> = trace.u.iter().map(|&u| derivs.z(u)).collect();
    let sq = |r: std::ops::Range<usize>| r.map(|i| (predicted[i] - data.y[i]).powi(2)).sum::<f64>();
    let (sse_fit, sse_hold) = (sq(0..n_fit), sq(n_fit..data.y.len()));
    let n_hold = data.y.len() - n_fit;
    let cov = covariance(data, &plant, &trace, &derivs, sse_fit, found.bounds.d_max);
    let p = cov.params.len() + usize::from(found.static_lag);
    let sigma = (sse_fit / (n_fit.saturating_sub(p).max(1)) as f64).sqrt();
    plant.noise_std_mm = sigma;
    let mut se = PlantStdErrors {
        f_mm: cov.se(0),
        f_theta_deg: cov.se(1),
        f_psi_deg: cov.se(2),
        f_s1_mm: cov.se(3),
        f_s2_mm: cov.se(4),
        actuator_lag_s: cov.se(5),
        delay_s: cov.se(6),
        noise_std_mm: Some(sigma / (2.0 * n_fit.saturating_sub(p).max(1) as f64).sqrt()),
    };
    if found.static_lag {
        se.delay_s = Some(data.period_s / 12f64.sqrt());
    }
    let static_map = static_map(data, &derivs, &cov);
    let map_std_mm = static_map.iter().map(|p| p.std_mm).try_fold(0.0f64, |m, s| s.map(|s| m.max(s)));
    let correlations = correlations(&cov);
    let poorly_determined = poorly_determined(data, &plant, &se, &correlations, map_std_mm, &found, opts);
    let point = |i: usize| -> PredictionPoint { (data.times[i] + data.origin, data.y[i], predicted[i]) };
    let fit_stride = n_fit.div_ceil(FIT_PREDICTION_POINTS).max(1);
    FitReport {
        plant,
        std_errors: se,
        correlations,
        starts: found.starts,
        winning_start: found.winning_start,
        same_optimum: found.same_optimum,
        delay_profile: found.delay_profile,
        n_stage: found.n_stage,
        rms_fit_mm: (sse_fit / n_fit as f64).sqrt(),
        rms_holdout_mm: (sse_hold / n_hold.max(1) as f64).sqrt(),
        n_fit,
        n_holdout: n_hold,
        applied_u_range_v: data.abs_range,
        applied_u_signed_range_v: data.signed_range,
        static_map,
        map_std_mm,
        poorly_determined,
        holdout_prediction: (n_fit..data.y.len()).map(point).collect(),
        fit_prediction: (0..n_fit).step_by(fit_stride).map(point).collect(),
    }
}

/// Without a lag the residuals are constant in d between stamp offsets: the delay is moved to
/// the whole number of periods below it when that gives the same residuals (on the emulator's
/// stamps, the plateau [nh, (n+1)h) is the emulator's n steps).
fn plateau_start(data: &Prepared, derivs: &MapDerivatives, delay_s: f64) -> f64 {
    let h = data.period_s;
    let whole = (delay_s / h + 1e-6).floor() * h;
    if whole == delay_s {
        return delay_s;
    }
    let times = &data.times[..data.n_fit];
    let sse = |d: f64| -> f64 {
        let mut trace = Trace::default();
        effective_input(&data.applied, times, 0.0, d, &mut trace);
        trace.u.iter().zip(&data.y).map(|(&u, &y)| (derivs.z(u) - y).powi(2)).sum()
    };
    let (at, below) = (sse(delay_s), sse(whole));
    if (below - at).abs() <= 1e-12 * at {
        whole
    } else {
        delay_s
    }
}

/// cov = σ²·(JᵀJ)⁻¹ over the fitted part: the map's columns and τ's analytic (through the
/// lag), d's a central difference of step h/4 (one-sided at its bounds). With τ reported as 0
/// only the map is covered.
fn covariance(
    data: &Prepared,
    plant: &FittedPlant,
    trace: &Trace,
    derivs: &MapDerivatives,
    sse: f64,
    d_max: f64,
) -> Covariance {
    let n_fit = data.n_fit;
    let times = &data.times[..n_fit];
    let tau = plant.actuator_lag_s;
    let lagged = tau > 0.0;
    let params: Vec<usize> = if lagged { (0..7).collect() } else { (0..5).collect() };
    let mut d_col = Vec::new();
    if lagged {
        let h = data.period_s / 4.0;
        let (lo, hi) = ((plant.delay_s - h).max(0.0), (plant.delay_s + h).min(d_max.max(plant.delay_s)));
        let (mut tlo, mut thi) = (Trace::default(), Trace::default());
        effective_input(&data.applied, times, tau, lo, &mut tlo);
        effective_input(&data.applied, times, tau, hi, &mut thi);
        d_col = (0..n_fit).map(|i| (derivs.z(thi.u[i]) - derivs.z(tlo.u[i])) / (hi - lo)).collect();
    }
    let p = params.len();
    let mut jtj = DMatrix::<f64>::zeros(p, p);
    let mut row = vec![0.0; p];
    for (i, &u) in trace.u[..n_fit].iter().enumerate() {
        let partials = derivs.partials(u);
        row[..5].copy_from_slice(&partials.map);
        if lagged {
            row[5] = partials.du * trace.du_dq[i] / tau;
            row[6] = d_col[i];
        }
        for a in 0..p {
            for b in a..p {
                jtj[(a, b)] += row[a] * row[b];
            }
        }
    }
    for a in 0..p {
        for b in 0..a {
            jtj[(a, b)] = jtj[(b, a)];
        }
    }
    let sigma2 = sse / (n_fit.saturating_sub(p).max(1)) as f64;
    let scale: Vec<f64> = (0..p).map(|a| jtj[(a, a)].sqrt()).collect();
    let cov = if scale.iter().all(|s| *s > 0.0 && s.is_finite()) {
        let scaled = DMatrix::from_fn(p, p, |a, b| jtj[(a, b)] / (scale[a] * scale[b]));
        scaled.cholesky().map(|c| {
            let inv = c.inverse();
            DMatrix::from_fn(p, p, |a, b| sigma2 * inv[(a, b)] / (scale[a] * scale[b]))
        })
    } else {
        None
    };
    Covariance { params, cov }
}

/// The fitted z(u) over the signed applied range, with √(gᵀ·C_map·g) at each point.
fn static_map(data: &Prepared, derivs: &MapDerivatives, cov: &Covariance) -> Vec<StaticMapPoint> {
    let (lo, hi) = data.signed_range;
    (0..MAP_POINTS)
        .map(|k| {
            let u = lo + (hi - lo) * k as f64 / (MAP_POINTS - 1) as f64;
            let g = derivs.partials(u).map;
            let std_mm = cov.cov.as_ref().map(|c| {
                let mut v = 0.0;
                for a in 0..5 {
                    for b in 0..5 {
                        v += g[a] * c[(a, b)] * g[b];
                    }
                }
                v.max(0.0).sqrt()
            });
            StaticMapPoint { u_v: u, z_mm: derivs.z(u), std_mm }
        })
        .collect()
}

fn correlations(cov: &Covariance) -> Correlations {
    let Some(c) = &cov.cov else {
        return Correlations::default();
    };
    let p = cov.params.len();
    let sd: Vec<f64> = (0..p).map(|a| c[(a, a)].max(0.0).sqrt()).collect();
    Correlations {
        names: cov.params.iter().map(|&k| NAMES[k].to_string()).collect(),
        rows: (0..p).map(|a| (0..p).map(|b| c[(a, b)] / (sd[a] * sd[b])).collect()).collect(),
    }
}

/// One sentence per poorly determined parameter or pair, and per bound reached.
fn poorly_determined(
    data: &Prepared,
    plant: &FittedPlant,
    se: &PlantStdErrors,
    corr: &Correlations,
    map_std_mm: Option<f64>,
    found: &Found,
    opts: &FitOptions,
) -> Vec<String> {
    let h = data.period_s;
    let values = [
        plant.f_mm,
        plant.f_theta_deg,
        plant.f_psi_deg,
        plant.f_s1_mm,
        plant.f_s2_mm,
        plant.actuator_lag_s,
        plant.delay_s,
    ];
    let ses = [se.f_mm, se.f_theta_deg, se.f_psi_deg, se.f_s1_mm, se.f_s2_mm, se.actuator_lag_s, se.delay_s];
    let floors = [0.1, 1.0, 1.0, 0.1, 0.1, h, h];
    let (lo, hi) = data.abs_range;
    let band = map_std_mm.map_or("an unknown band".to_string(), |s| format!("±{s:.3} mm"));
    let mut out = Vec::new();
    if corr.names.is_empty() && !found.static_lag {
        out.push(format!(
            "The parameters are not separately determined (JᵀJ is singular at the optimum); the map z(u) over |u| \
             {lo:.2}–{hi:.2} V is reproduced, but no standard error or correlation can be given."
        ));
    }
    for k in 0..7 {
        if let Some(s) = ses[k] {
            let rel = s / values[k].abs().max(floors[k]);
            if rel > REL_SE_MAX && !(k == 6 && found.static_lag) {
                out.push(format!(
                    "{} = {:.4} ± {s:.3} {} ({:.0} % of its value): the data do not fix it.",
                    NAMES[k],
                    values[k],
                    UNITS[k],
                    100.0 * rel
                ));
            }
        }
    }
    for a in 0..corr.names.len() {
        for b in a + 1..corr.names.len() {
            let c = corr.rows[a][b];
            if c.abs() <= CORR_MAX {
                continue;
            }
            let (na, nb) = (&corr.names[a], &corr.names[b]);
            let both_map = NAMES[..5].contains(&na.as_str()) && NAMES[..5].contains(&nb.as_str());
            out.push(if both_map {
                format!(
                    "{na} and {nb} are correlated {c:+.3}: the data fix a combination of them, not each alone \
                     (the map z(u) itself is determined to {band} over |u| {lo:.2}–{hi:.2} V)."
                )
            } else {
                format!(
                    "{na} and {nb} are correlated {c:+.3}: the data fix a combination of them (for the lag and the \
                     delay, the response's total delay) better than each; their standard errors include this."
                )
            });
        }
    }
    if found.static_lag {
        out.push(format!(
            "actuator_lag_s: no lag above {:.4} s (a tenth of the period) shows at this sampling, so it is reported as 0 \
             (the static model) and delay_s is resolved to one stamp interval only.",
            0.1 * h
        ));
    } else if plant.actuator_lag_s >= 0.999 * opts.lag_max_s {
        out.push(format!("actuator_lag_s reached its bound lag_max_s = {} s: the lag may be longer.", opts.lag_max_s));
    }
    if plant.delay_s >= opts.delay_max_s - 1e-12 && opts.delay_max_s > 0.0 {
        out.push(format!(
            "delay_s reached its bound delay_max_s = {} s: the dead time may be longer.",
            opts.delay_max_s
        ));
    }
    out
}
