//! The lag and delay located before the map is fitted: for each (d, τ) on a grid, the best
//! *smooth* map of u_eff(t − d) — z = c₀ + sign(u)·Σₖ cₖ·(Tₖ(2|u|/a_max − 1) − Tₖ(−1)), a
//! Chebyshev series in |u| that vanishes at 0, fitted by linear least squares — and its
//! residual. Linear in its coefficients, this profile has no local minima of the map's own
//! (the five constants' valleys), so its best point is the basin of (d, τ) the multistart
//! starts in.

use nalgebra::{DMatrix, DVector};

use super::predictor::{effective_input, Trace};
use super::problem::Samples;
use super::DelayPoint;

/// The Chebyshev series' degree.
const DEGREE: usize = 16;
/// Unknowns: c₀ and c₁..c_DEGREE.
const UNKNOWNS: usize = DEGREE + 1;
/// Lags of the grid besides 0, log-spaced from `period/5` to the largest allowed.
const LAG_POINTS: usize = 12;

/// The profile: the smooth map's rms residual at each (lag, delay) of the grid.
#[derive(Debug, Clone)]
pub(super) struct LagDelay {
    /// The delays of the grid, s, ascending.
    pub delays: Vec<f64>,
    /// The lags of the grid, s.
    pub lags: Vec<f64>,
    /// rms[lag][delay], mm, on the subset.
    pub rms: Vec<Vec<f64>>,
}

impl LagDelay {
    /// The best delay at lag index `k` and its rms (the first of equal ones: the shortest).
    pub(super) fn best_delay_at(&self, k: usize) -> (f64, f64) {
        let row = &self.rms[k];
        let j = (0..row.len()).fold(0, |b, j| if row[j] < row[b] { j } else { b });
        (self.delays[j], row[j])
    }

    /// The best (delay, lag, rms) of the whole grid.
    pub(super) fn best(&self) -> (f64, f64, f64) {
        let k =
            (0..self.lags.len()).fold(0, |b, k| if self.best_delay_at(k).1 < self.best_delay_at(b).1 { k } else { b });
        let (d, rms) = self.best_delay_at(k);
        (d, self.lags[k], rms)
    }

    /// For each delay, the lag with the smallest rms and that rms.
    pub(super) fn curve(&self) -> Vec<DelayPoint> {
        (0..self.delays.len())
            .map(|j| {
                let k = (0..self.lags.len()).fold(0, |b, k| if self.rms[k][j] < self.rms[b][j] { k } else { b });
                DelayPoint { delay_s: self.delays[j], lag_s: self.lags[k], rms_mm: self.rms[k][j] }
            })
            .collect()
    }
}

/// The delays of the grid: [0, d_max] at h/2, or in 64 intervals when that is coarser.
pub(super) fn delay_grid(d_max: f64, period_s: f64) -> Vec<f64> {
    if d_max <= 0.0 {
        return vec![0.0];
    }
    let step = if d_max / (period_s / 2.0) <= 64.0 { period_s / 2.0 } else { d_max / 64.0 };
    let n = (d_max / step - 1e-9).ceil() as usize;
    (0..=n).map(|g| (g as f64 * step).min(d_max)).collect()
}

/// The lags of the grid: 0, then [`LAG_POINTS`] log-spaced from h/5 to `lag_max_s`, then
/// `extra` (the multistart's lag starts, within `lag_max_s`).
pub(super) fn lag_grid(lag_max_s: f64, period_s: f64, extra: &[f64]) -> Vec<f64> {
    let lo = (period_s / 5.0).min(lag_max_s);
    let mut lags = vec![0.0];
    lags.extend((0..LAG_POINTS).map(|k| lo * (lag_max_s / lo).powf(k as f64 / (LAG_POINTS - 1) as f64)));
    lags.extend(extra.iter().map(|l| l.min(lag_max_s)));
    lags
}

/// Scans the (d, τ) grid on `sub`; `a_max` is the largest |u| applied.
pub(super) fn scan(sub: Samples<'_>, a_max: f64, delays: &[f64], lags: &[f64]) -> LagDelay {
    let mut work = Normal::new();
    let mut trace = Trace::default();
    let m = sub.y.len() as f64;
    let rms = lags
        .iter()
        .map(|&tau| {
            delays
                .iter()
                .map(|&d| {
                    effective_input(sub.applied, sub.times, tau, d, &mut trace);
                    (work.sse(&trace.u, sub.y, a_max.max(1e-9)) / m).sqrt()
                })
                .collect()
        })
        .collect();
    LagDelay { delays: delays.to_vec(), lags: lags.to_vec(), rms }
}

/// The normal equations of the smooth map, reused across the grid.
struct Normal {
    ata: DMatrix<f64>,
    atb: DVector<f64>,
    phi: [f64; UNKNOWNS],
}

impl Normal {
    fn new() -> Self {
        Self { ata: DMatrix::zeros(UNKNOWNS, UNKNOWNS), atb: DVector::zeros(UNKNOWNS), phi: [0.0; UNKNOWNS] }
    }

    /// The basis at u: 1, then sign(u)·(Tₖ(2|u|/a_max − 1) − (−1)ᵏ).
    fn basis(&mut self, u: f64, a_max: f64) {
        let t = 2.0 * (u.abs() / a_max).min(1.0) - 1.0;
        let sign = finstack_model::fin_model::sign(u);
        let (mut prev, mut cur) = (1.0, t);
        let mut parity = -1.0;
        self.phi[0] = 1.0;
        for k in 1..UNKNOWNS {
            self.phi[k] = sign * (cur - parity);
            (prev, cur) = (cur, 2.0 * t * cur - prev);
            parity = -parity;
        }
    }

    /// The residual sum of squares of the best smooth map of `u` to `y` (∞ if singular).
    fn sse(&mut self, u: &[f64], y: &[f64], a_max: f64) -> f64 {
        self.ata.fill(0.0);
        self.atb.fill(0.0);
        for (&ui, &yi) in u.iter().zip(y) {
            self.basis(ui, a_max);
            for a in 0..UNKNOWNS {
                self.atb[a] += self.phi[a] * yi;
                for b in a..UNKNOWNS {
                    self.ata[(a, b)] += self.phi[a] * self.phi[b];
                }
            }
        }
        let ridge = 1e-12 * (0..UNKNOWNS).map(|a| self.ata[(a, a)]).sum::<f64>();
        for a in 0..UNKNOWNS {
            self.ata[(a, a)] += ridge;
            for b in 0..a {
                self.ata[(a, b)] = self.ata[(b, a)];
            }
        }
        let Some(chol) = self.ata.clone().cholesky() else {
            return f64::INFINITY;
        };
        let c = chol.solve(&self.atb);
        let mut sse = 0.0;
        for (&ui, &yi) in u.iter().zip(y) {
            self.basis(ui, a_max);
            let z: f64 = self.phi.iter().zip(c.iter()).map(|(p, c)| p * c).sum();
            sse += (z - yi).powi(2);
        }
        sse
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The smooth map fits the model's own map to far below a typical noise.
    #[test]
    fn fit_profile_series_represents_the_model_map() {
        let model = super::super::predictor::model(105.0, 35.0, &[-1.5, 30.0, -25.0, -2.0, -4.0]);
        let u: Vec<f64> = (0..2001).map(|k| -8.0 + 16.0 * k as f64 / 2000.0).collect();
        let y: Vec<f64> = u.iter().map(|&u| model.z_mm(u, 0.0)).collect();
        let rms = (Normal::new().sse(&u, &y, 8.0) / u.len() as f64).sqrt();
        assert!(rms < 0.01, "degree-{DEGREE} series leaves {rms} mm");
    }
}
