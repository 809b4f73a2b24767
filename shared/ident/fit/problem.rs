//! The least-squares problem Levenberg–Marquardt solves: residuals `ŷᵢ − yᵢ` of the predictor
//! over one set of measured samples, parameters `x = [f, f_θ, f_ψ, f_s1, f_s2, ln τ, (d)]`.
//!
//! The Jacobian is analytic through the lag (∂u_eff/∂ln τ and ∂u_eff/∂d propagated with the
//! state) and by forward differences of [`FinModel`](finstack_model::fin_model::FinModel) for
//! the map's own partials. Bounds are kept by projection in `set_params`: ln τ in
//! [ln τ_min, ln τ_max], d in [0, d_max].

use std::cell::RefCell;

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt, MinimizationReport, TerminationReason};
use nalgebra::{storage::Owned, DMatrix, DVector, Dyn};

use super::predictor::{effective_input, MapDerivatives, Trace};

/// Index of ln τ in the parameter vector.
pub(super) const Q: usize = 5;
/// Index of d in the parameter vector (when it is free).
pub(super) const D: usize = 6;

/// The samples one problem fits, on the fit's shifted clock.
#[derive(Debug, Clone, Copy)]
pub(super) struct Samples<'a> {
    /// (t_s, u_v) stamps, sorted.
    pub applied: &'a [(f64, f64)],
    /// Measurement times, sorted.
    pub times: &'a [f64],
    /// Measured positions.
    pub y: &'a [f64],
    /// The geometry.
    pub s_mm: f64,
    /// Rod length.
    pub l_mm: f64,
}

/// The bounds of the dynamic parameters.
#[derive(Debug, Clone, Copy)]
pub(super) struct Bounds {
    /// ln τ's lower bound.
    pub q_min: f64,
    /// ln τ's upper bound.
    pub q_max: f64,
    /// d's upper bound, s.
    pub d_max: f64,
}

/// One least-squares problem: the samples, the current parameters, and `d` when it is held.
pub(super) struct Problem<'a> {
    samples: Samples<'a>,
    bounds: Bounds,
    x: DVector<f64>,
    /// The delay when it is not a parameter.
    fixed_delay: Option<f64>,
    trace: RefCell<Trace>,
}

impl<'a> Problem<'a> {
    /// A problem from `x0` (6 entries: d held at `fixed_delay`; 7: d free).
    pub(super) fn new(samples: Samples<'a>, bounds: Bounds, x0: &[f64], fixed_delay: Option<f64>) -> Self {
        assert_eq!(x0.len(), if fixed_delay.is_some() { 6 } else { 7 });
        let mut p = Self { samples, bounds, x: DVector::from_column_slice(x0), fixed_delay, trace: RefCell::default() };
        let x = p.x.clone();
        p.set_params(&x);
        p
    }

    /// The current parameters as `[f, f_θ, f_ψ, f_s1, f_s2, ln τ, d]`.
    pub(super) fn full_params(&self) -> [f64; 7] {
        let x = &self.x;
        [x[0], x[1], x[2], x[3], x[4], x[Q], self.delay()]
    }

    fn delay(&self) -> f64 {
        self.fixed_delay.unwrap_or_else(|| self.x[D])
    }

    fn tau(&self) -> f64 {
        self.x[Q].exp()
    }

    /// Recomputes the lag trace at the current parameters.
    fn refresh(&self) {
        let s = &self.samples;
        effective_input(s.applied, s.times, self.tau(), self.delay(), &mut self.trace.borrow_mut());
    }

    /// The sum of squared residuals at the current parameters.
    pub(super) fn sse(&self) -> f64 {
        self.residuals().map_or(f64::INFINITY, |r| r.norm_squared())
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Problem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.x.copy_from(x);
        self.x[Q] = self.x[Q].clamp(self.bounds.q_min, self.bounds.q_max);
        if self.fixed_delay.is_none() {
            self.x[D] = self.x[D].clamp(0.0, self.bounds.d_max);
        }
    }

    fn params(&self) -> DVector<f64> {
        self.x.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        self.refresh();
        let s = &self.samples;
        let map = MapDerivatives::new(s.s_mm, s.l_mm, &self.x.as_slice()[..5]);
        let trace = self.trace.borrow();
        let r = DVector::from_iterator(s.y.len(), trace.u.iter().zip(s.y).map(|(&u, &y)| map.z(u) - y));
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        self.refresh();
        let s = &self.samples;
        let map = MapDerivatives::new(s.s_mm, s.l_mm, &self.x.as_slice()[..5]);
        let trace = self.trace.borrow();
        let mut j = DMatrix::zeros(s.y.len(), self.x.len());
        let free_delay = self.fixed_delay.is_none();
        for i in 0..s.y.len() {
            let p = map.partials(trace.u[i]);
            for k in 0..5 {
                j[(i, k)] = p.map[k];
            }
            j[(i, Q)] = p.du * trace.du_dq[i];
            if free_delay {
                j[(i, D)] = p.du * trace.du_dd[i];
            }
        }
        j.iter().all(|v| v.is_finite()).then_some(j)
    }
}

/// What one Levenberg–Marquardt run ended with.
#[derive(Debug, Clone)]
pub(super) struct Solved {
    /// `[f, f_θ, f_ψ, f_s1, f_s2, ln τ, d]` at the end.
    pub x: [f64; 7],
    /// ½·SSE at the end (infinite when the residuals were not finite).
    pub cost: f64,
    /// Whether LM stopped on a convergence criterion.
    pub converged: bool,
    /// LM's termination reason, as text.
    pub termination: String,
    /// Residual evaluations LM made.
    pub evaluations: usize,
}

/// Runs LM from `x0` on `samples`; `patience` bounds its evaluations at patience·(n + 1).
pub(super) fn solve(
    samples: Samples<'_>,
    bounds: Bounds,
    x0: &[f64],
    fixed_delay: Option<f64>,
    patience: usize,
) -> Solved {
    let problem = Problem::new(samples, bounds, x0, fixed_delay);
    let lm =
        LevenbergMarquardt::new().with_ftol(1e-12).with_xtol(1e-10).with_gtol(1e-12).with_patience(patience.max(1));
    let (problem, report): (Problem<'_>, MinimizationReport<f64>) = lm.minimize(problem);
    // LM reports the objective of its last accepted point; re-evaluate at the (projected)
    // parameters it left in the problem.
    let cost = 0.5 * problem.sse();
    let converged = cost.is_finite()
        && (report.termination.was_successful()
            || matches!(report.termination, TerminationReason::NoImprovementPossible(_)));
    Solved {
        x: problem.full_params(),
        cost,
        converged,
        termination: format!("{:?}", report.termination),
        evaluations: report.number_of_evaluations,
    }
}
