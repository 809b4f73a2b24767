//! The paper's controller: an extended state observer (ESO, eq. 9) and a nonlinear error
//! feedback law (NLEF, eqs. 20–21), discretised as DESIGN.md §5 prescribes.
//!
//! At sample k with period h, measurement y_k and reference z_d(t_k), starting from
//! ẑ1_0 = ẑ2_0 = 0:
//! ```text
//! e_k = ẑ1_k − y_k
//! r_k = z_d(t_k) − y_k
//! u_k = clamp((−ẑ2_k + k·fal(r_k, α, δ)) / b0, −u_max, u_max)          (eq. 20)
//! euler: ẑ1_{k+1} = ẑ1_k + h·(ẑ2_k − ξ1·e_k + b0·u_k)                   (eq. 9)
//!        ẑ2_{k+1} = ẑ2_k + h·(−ξ2·e_k)
//! zoh:   [ẑ1 ẑ2]_{k+1} = Ad·[ẑ1 ẑ2]_k + Bd·[u_k y_k]
//! ```
//! The observer is fed the clamped u that was actually applied. Units: z and y in mm, u in V,
//! ẑ2 in mm/s.
//!
//! ```
//! use finstack_model::adrc::Adrc;
//! use finstack_model::params::AdrcGains;
//! let mut ctl = Adrc::new(&AdrcGains::default(), 0.01);
//! let step = ctl.step(0.0, 35.0); // at rest, 35 mm asked for
//! assert!(step.u_v > 0.0);        // inflate the lower chamber
//! assert_eq!(step.z1_hat_mm, 0.0); // estimates as used in this cycle, before the update
//! ```

use nalgebra::{Matrix2, Matrix4, Vector2};

use crate::fin_model::sign;
use crate::params::{AdrcGains, Discretization};

/// Han's nonlinear gain (eq. 21):
/// `fal(r, α, δ) = r / δ^(1−α)` for |r| ≤ δ, else `|r|^α · sign(r)`.
///
/// Linear near zero (avoiding the infinite slope of |r|^α at 0), continuous at |r| = δ,
/// odd in r.
pub fn fal(r: f64, alpha: f64, delta: f64) -> f64 {
    Fal::new(alpha, delta).eval(r)
}

/// `fal` with δ^(1−α) computed once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fal {
    alpha: f64,
    delta: f64,
    delta_pow: f64,
}

impl Fal {
    /// `fal(·, alpha, delta)`; needs 0 < α < 1, δ > 0.
    pub fn new(alpha: f64, delta: f64) -> Self {
        Self { alpha, delta, delta_pow: delta.powf(1.0 - alpha) }
    }

    /// Evaluates eq. (21).
    pub fn eval(&self, r: f64) -> f64 {
        if r.abs() <= self.delta {
            r / self.delta_pow
        } else {
            r.abs().powf(self.alpha) * sign(r)
        }
    }
}

/// The extended state observer of eq. (9): ẑ1 tracks the output z1 = y, ẑ2 the total
/// disturbance z2.
#[derive(Debug, Clone, PartialEq)]
pub struct Eso {
    z1_hat_mm: f64,
    z2_hat: f64,
    h: f64,
    xi1: f64,
    xi2: f64,
    b0: f64,
    /// `(Ad, Bd)` for `zoh`, computed once.
    zoh: Option<(Matrix2<f64>, Matrix2<f64>)>,
}

impl Eso {
    /// An observer at ẑ1 = ẑ2 = 0 with gains ξ1, ξ2, input gain b0, period `h_s`.
    pub fn new(cfg: &AdrcGains, h_s: f64) -> Self {
        let zoh = (cfg.discretization == Discretization::Zoh).then(|| zoh_matrices(cfg, h_s));
        Self { z1_hat_mm: 0.0, z2_hat: 0.0, h: h_s, xi1: cfg.xi1, xi2: cfg.xi2, b0: cfg.b0, zoh }
    }

    /// ẑ1 in mm.
    pub fn z1_hat_mm(&self) -> f64 {
        self.z1_hat_mm
    }

    /// ẑ2 in mm/s.
    pub fn z2_hat(&self) -> f64 {
        self.z2_hat
    }

    /// New gains ξ1, ξ2, b0 (a live change): the estimates are kept; a zero-order hold's
    /// matrices are recomputed only when a gain they depend on changed.
    pub fn retune(&mut self, cfg: &AdrcGains) {
        let changed = (self.xi1, self.xi2, self.b0) != (cfg.xi1, cfg.xi2, cfg.b0);
        if changed && self.zoh.is_some() {
            self.zoh = Some(zoh_matrices(cfg, self.h));
        }
        (self.xi1, self.xi2, self.b0) = (cfg.xi1, cfg.xi2, cfg.b0);
    }

    /// Overwrites the estimates (used to re-seed after an outage).
    pub fn set_estimates(&mut self, z1_hat_mm: f64, z2_hat: f64) {
        self.z1_hat_mm = z1_hat_mm;
        self.z2_hat = z2_hat;
    }

    /// Advances the estimates by one period with the applied input `u_v` and measurement
    /// `y_mm`.
    pub fn update(&mut self, u_v: f64, y_mm: f64) {
        match &self.zoh {
            None => {
                let e = self.z1_hat_mm - y_mm;
                let z1 = self.z1_hat_mm + self.h * (self.z2_hat - self.xi1 * e + self.b0 * u_v);
                let z2 = self.z2_hat + self.h * (-self.xi2 * e);
                self.z1_hat_mm = z1;
                self.z2_hat = z2;
            }
            Some((ad, bd)) => {
                let next = ad * Vector2::new(self.z1_hat_mm, self.z2_hat) + bd * Vector2::new(u_v, y_mm);
                self.z1_hat_mm = next[0];
                self.z2_hat = next[1];
            }
        }
    }
}

/// The exact zero-order-hold discretisation of `ż = A·z + B·[u y]` with
/// `A = [[−ξ1, 1], [−ξ2, 0]]`, `B = [[b0, ξ1], [0, ξ2]]`: the top blocks of
/// `exp([[A, B], [0, 0]]·h) = [[Ad, Bd], [0, I]]`.
pub fn zoh_matrices(cfg: &AdrcGains, h_s: f64) -> (Matrix2<f64>, Matrix2<f64>) {
    #[rustfmt::skip]
    let m = Matrix4::new(
        -cfg.xi1, 1.0, cfg.b0, cfg.xi1,
        -cfg.xi2, 0.0, 0.0,    cfg.xi2,
        0.0,      0.0, 0.0,    0.0,
        0.0,      0.0, 0.0,    0.0,
    ) * h_s;
    let e = m.exp();
    (e.fixed_view::<2, 2>(0, 0).into_owned(), e.fixed_view::<2, 2>(0, 2).into_owned())
}

/// The nonlinear error feedback law of eq. (20) with saturation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nlef {
    k: f64,
    fal: Fal,
    b0: f64,
    u_max_v: f64,
}

impl Nlef {
    /// The law with gain k, fal(α, δ), input gain b0 and limit u_max.
    pub fn new(cfg: &AdrcGains) -> Self {
        Self { k: cfg.k, fal: Fal::new(cfg.alpha, cfg.delta), b0: cfg.b0, u_max_v: cfg.u_max_v }
    }

    /// `clamp((−ẑ2 + k·fal(r)) / b0, −u_max, u_max)` in volts.
    pub fn control_v(&self, z2_hat: f64, r_mm: f64) -> f64 {
        ((-z2_hat + self.k * self.fal.eval(r_mm)) / self.b0).clamp(-self.u_max_v, self.u_max_v)
    }

    /// The saturation limit u_max in volts.
    pub fn u_max_v(&self) -> f64 {
        self.u_max_v
    }
}

/// What one controller cycle computed. The estimates are those *used* in the cycle, before
/// the observer update (DESIGN.md §6, trajectory row k).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AdrcStep {
    /// Tracking error r_k = z_d − y in mm.
    pub r_mm: f64,
    /// Command u_k in volts (clamped).
    pub u_v: f64,
    /// ẑ1_k in mm.
    pub z1_hat_mm: f64,
    /// ẑ2_k in mm/s.
    pub z2_hat: f64,
}

/// ESO + NLEF: the whole control law, one `step` per sample. Pure: no clock, IPC or
/// allocation, so the real-time loop, `finstack sim` and the benches call the same code.
#[derive(Debug, Clone, PartialEq)]
pub struct Adrc {
    eso: Eso,
    nlef: Nlef,
}

impl Adrc {
    /// A controller at rest (ẑ = 0) for sampling period `h_s`.
    pub fn new(cfg: &AdrcGains, h_s: f64) -> Self {
        Self { eso: Eso::new(cfg, h_s), nlef: Nlef::new(cfg) }
    }

    /// The observer.
    pub fn eso(&self) -> &Eso {
        &self.eso
    }

    /// New gains for the observer and the feedback law (a live change), keeping the
    /// observer's estimates.
    pub fn retune(&mut self, cfg: &AdrcGains) {
        self.eso.retune(cfg);
        self.nlef = Nlef::new(cfg);
    }

    /// The observer, mutably (for re-seeding after an outage).
    pub fn eso_mut(&mut self) -> &mut Eso {
        &mut self.eso
    }

    /// The feedback law.
    pub fn nlef(&self) -> &Nlef {
        &self.nlef
    }

    /// One sample: the command for measurement `y_mm` and reference `z_d_mm`, then the
    /// observer update with that (clamped) command.
    pub fn step(&mut self, y_mm: f64, z_d_mm: f64) -> AdrcStep {
        self.step_applying(y_mm, z_d_mm, None)
    }

    /// [`Adrc::step`], with the observer fed `applied_v` instead of the command it computed
    /// when one is given: what went into the plant when the command was not this
    /// controller's (an open-loop replay with other gains, `finstack replay --set`).
    pub fn step_applying(&mut self, y_mm: f64, z_d_mm: f64, applied_v: Option<f64>) -> AdrcStep {
        let z1_hat_mm = self.eso.z1_hat_mm;
        let z2_hat = self.eso.z2_hat;
        let r_mm = z_d_mm - y_mm;
        let u_v = self.nlef.control_v(z2_hat, r_mm);
        self.eso.update(applied_v.unwrap_or(u_v), y_mm);
        AdrcStep { r_mm, u_v, z1_hat_mm, z2_hat }
    }
}
