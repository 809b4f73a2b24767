//! The continuous-time predictor: the applied voltage through the first-order lag, read at
//! t − d, and the model's z of it.
//!
//! The applied voltage is piecewise constant: stamp j applies `u_j` from `t_j` on. A stamp takes
//! effect strictly after its own time (by [`STEP_TIME_EPS_S`]), so a measurement stamped at the
//! same instant as a command still sees the previous one, as in the lockstep emulator. Before
//! the first stamp the fin is at rest: u = u_eff = 0.

use finstack_model::fin_model::FinModel;
use finstack_model::params::{FinParams, FnSpec, STEP_TIME_EPS_S};

/// Relative tolerance under which two intervals count as equal, so that their decay
/// `exp(−Δ/τ)` is computed once (a regular recording computes a few exponentials per pass).
/// Stamps k·h differ from h by rounding (~1e-13 s at 600 s); the decay's error from reusing
/// is below 1e-9·Δ/τ, relative.
const SAME_INTERVAL_RTOL: f64 = 1e-9;

/// The effective input at each evaluation time, with its derivatives.
#[derive(Debug, Clone, Default)]
pub(super) struct Trace {
    /// u_eff(t_i − d), V.
    pub u: Vec<f64>,
    /// ∂u_eff(t_i − d)/∂ln τ, V.
    pub du_dq: Vec<f64>,
    /// ∂u_eff(t_i − d)/∂d, V/s.
    pub du_dd: Vec<f64>,
}

/// `exp(−dt/τ)`, recomputed only when `dt` differs from the previous call's.
struct DecayCache {
    tau: f64,
    dt: f64,
    decay: f64,
}

impl DecayCache {
    fn new(tau: f64) -> Self {
        Self { tau, dt: f64::NAN, decay: f64::NAN }
    }

    fn decay(&mut self, dt: f64) -> f64 {
        if (dt - self.dt).abs() > SAME_INTERVAL_RTOL * dt.abs() || self.dt.is_nan() {
            self.dt = dt;
            self.decay = (-dt / self.tau).exp();
        }
        self.decay
    }
}

/// The lag's state at the start of the current input segment.
struct Segment {
    /// The segment's start (its stamp), or −∞ before the first stamp.
    t: f64,
    /// The voltage applied over the segment.
    u: f64,
    /// u_eff at the segment's start.
    e: f64,
    /// ∂e/∂ln τ.
    de: f64,
}

/// Fills `out` with u_eff(tᵢ − d) for the sorted `times`, with lag `tau_s` (0: u_eff = u) and
/// its derivatives by ln τ and by d (both 0 when τ = 0). The pass walks the stamps once.
pub(super) fn effective_input(applied: &[(f64, f64)], times: &[f64], tau_s: f64, delay_s: f64, out: &mut Trace) {
    let n = times.len();
    out.u.resize(n, 0.0);
    out.du_dq.resize(n, 0.0);
    out.du_dd.resize(n, 0.0);
    let lagged = tau_s > 0.0;
    let mut stamps = DecayCache::new(tau_s);
    let mut evals = DecayCache::new(tau_s);
    let mut seg = Segment { t: f64::NEG_INFINITY, u: 0.0, e: 0.0, de: 0.0 };
    let mut next = 0usize;
    for (i, &t) in times.iter().enumerate() {
        let s = t - delay_s;
        while next < applied.len() && applied[next].0 + STEP_TIME_EPS_S < s {
            let (tj, uj) = applied[next];
            if seg.t.is_finite() {
                if lagged {
                    let dt = tj - seg.t;
                    let decay = stamps.decay(dt);
                    seg.de = seg.de * decay + (seg.e - seg.u) * decay * dt / tau_s;
                    seg.e = seg.u + (seg.e - seg.u) * decay;
                } else {
                    seg.e = seg.u;
                }
            }
            seg = Segment { t: tj, u: uj, ..seg };
            next += 1;
        }
        let (u, du_dq, du_dd) = if !seg.t.is_finite() {
            (0.0, 0.0, 0.0)
        } else if lagged {
            let dt = (s - seg.t).max(0.0);
            let decay = evals.decay(dt);
            let u = seg.u + (seg.e - seg.u) * decay;
            (u, seg.de * decay + (seg.e - seg.u) * decay * dt / tau_s, (u - seg.u) / tau_s)
        } else {
            (seg.u, 0.0, 0.0)
        };
        out.u[i] = u;
        out.du_dq[i] = du_dq;
        out.du_dd[i] = du_dd;
    }
}

/// The model with the five functions as the constants `map = [f, f_θ, f_ψ, f_s1, f_s2]`.
pub(super) fn model(s_mm: f64, l_mm: f64, map: &[f64]) -> FinModel {
    FinModel::new(&FinParams {
        s_mm,
        l_mm,
        f_mm: FnSpec::constant(map[0]),
        f_theta_deg: FnSpec::constant(map[1]),
        f_psi_deg: FnSpec::constant(map[2]),
        f_s1_mm: FnSpec::constant(map[3]),
        f_s2_mm: FnSpec::constant(map[4]),
        ..FinParams::default()
    })
}

/// The step of a forward difference in `x` (about √ε relative).
pub(super) fn fd_step(x: f64) -> f64 {
    1e-7 * x.abs().max(1.0)
}

/// The map's partial derivatives, by forward differences of the model.
pub(super) struct MapDerivatives {
    base: FinModel,
    /// Models with constant k + 1 (f_θ .. f_s2) raised by its step (z is linear in f).
    plus: [FinModel; 4],
    steps: [f64; 4],
}

/// The partials of z at one input.
#[derive(Debug, Clone, Copy)]
pub(super) struct Partials {
    /// ∂z/∂[f, f_θ, f_ψ, f_s1, f_s2].
    pub map: [f64; 5],
    /// ∂z/∂u, mm/V.
    pub du: f64,
}

impl MapDerivatives {
    /// The derivatives of the map with these constants.
    pub(super) fn new(s_mm: f64, l_mm: f64, map: &[f64]) -> Self {
        let steps: [f64; 4] = std::array::from_fn(|k| fd_step(map[k + 1]));
        let plus = std::array::from_fn(|k| {
            let mut p = [map[0], map[1], map[2], map[3], map[4]];
            p[k + 1] += steps[k];
            model(s_mm, l_mm, &p)
        });
        Self { base: model(s_mm, l_mm, map), plus, steps }
    }

    /// z(u).
    pub(super) fn z(&self, u: f64) -> f64 {
        self.base.z_mm(u, 0.0)
    }

    /// The partials of z at u.
    pub(super) fn partials(&self, u: f64) -> Partials {
        let z = self.base.z_mm(u, 0.0);
        let mut map = [1.0; 5];
        for k in 0..4 {
            map[k + 1] = (self.plus[k].z_mm(u, 0.0) - z) / self.steps[k];
        }
        let h = fd_step(u);
        Partials { map, du: (self.base.z_mm(u + h, 0.0) - z) / h }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lag pass reproduces a hand-stepped exponential and its derivatives numerically.
    #[test]
    fn fit_predictor_lag_matches_closed_form_and_derivatives() {
        let applied = [(0.0, 2.0), (0.5, -1.0), (1.2, 3.0)];
        let times = [-0.1, 0.0, 0.3, 0.5, 0.9, 1.2, 1.7];
        let (tau, d) = (0.2, 0.05);
        let mut tr = Trace::default();
        effective_input(&applied, &times, tau, d, &mut tr);
        let e05 = 2.0 * (1.0 - (-0.5f64 / tau).exp());
        let e12 = -1.0 + (e05 + 1.0) * (-0.7f64 / tau).exp();
        let want = |s: f64| -> f64 {
            if s <= 0.0 {
                0.0
            } else if s <= 0.5 {
                2.0 * (1.0 - (-s / tau).exp())
            } else if s <= 1.2 {
                -1.0 + (e05 + 1.0) * (-(s - 0.5) / tau).exp()
            } else {
                3.0 + (e12 - 3.0) * (-(s - 1.2) / tau).exp()
            }
        };
        for (i, &t) in times.iter().enumerate() {
            assert!((tr.u[i] - want(t - d)).abs() < 1e-12, "u at {t}: {} vs {}", tr.u[i], want(t - d));
        }
        let (mut hi, mut lo) = (Trace::default(), Trace::default());
        let hq: f64 = 1e-6;
        effective_input(&applied, &times, tau * hq.exp(), d, &mut hi);
        effective_input(&applied, &times, tau * (-hq).exp(), d, &mut lo);
        for i in 0..times.len() {
            let num = (hi.u[i] - lo.u[i]) / (2.0 * hq);
            assert!((num - tr.du_dq[i]).abs() < 1e-6, "du/dq at {i}: {num} vs {}", tr.du_dq[i]);
        }
        let hd = 1e-7;
        effective_input(&applied, &times, tau, d + hd, &mut hi);
        effective_input(&applied, &times, tau, d - hd, &mut lo);
        for i in 2..times.len() {
            let num = (hi.u[i] - lo.u[i]) / (2.0 * hd);
            assert!((num - tr.du_dd[i]).abs() < 1e-4, "du/dd at {i}: {num} vs {}", tr.du_dd[i]);
        }
    }

    /// Without a lag, a measurement stamped with a command sees the previous command.
    #[test]
    fn fit_predictor_static_sees_the_previous_stamp() {
        let applied = [(0.0, 1.0), (0.01, 2.0), (0.02, 3.0)];
        let mut tr = Trace::default();
        effective_input(&applied, &[0.0, 0.01, 0.02, 0.03], 0.0, 0.0, &mut tr);
        assert_eq!(tr.u, vec![0.0, 1.0, 2.0, 3.0]);
        effective_input(&applied, &[0.0, 0.01, 0.02, 0.03], 0.0, 0.01, &mut tr);
        assert_eq!(tr.u, vec![0.0, 0.0, 1.0, 2.0]);
    }
}
