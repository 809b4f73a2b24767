//! The pneumatic soft fin's kinematics (paper eqs. 1–5, DESIGN.md §4) and the plant that
//! steps it period by period.
//!
//! With a = |u| (volts) and the five model functions evaluated at t,
//! ```text
//! θ = f_θ(t)·a [deg],  ψ = 180° + f_ψ(t)·a [deg],  s1 = f_s1(t)·a,  s2 = f_s2(t)·a  [mm]
//! z̄ = (s + s1·s/L)·sin θ                                       0 ≤ s < L
//! z̄ = (L + s1)·sin θ + (s − L)(1 + s2/L)·sin(ψ − θ)              L ≤ s < 2L
//! z̄ = (L + s1)·sin θ + (s − L + s2)·sin(ψ − θ)                  2L ≤ s ≤ 3L
//! z  = f(t) + sign(u)·z̄                                          (eq. 1)
//! ```
//! The magnitude uses |u| and the direction sign(u), so the fin reaches both halves of the
//! paper's ±70 mm sine (read literally with signed u, eq. 1 is even in u).
//!
//! ```
//! use finstack_model::fin_model::FinModel;
//! use finstack_model::params::FinParams;
//! let model = FinModel::new(&FinParams::default());
//! assert_eq!(model.z_mm(0.0, 0.0), model.f_mm(0.0)); // no input: the disturbance alone
//! ```

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::params::{FinParams, FnSpec, Wave};

impl FnSpec {
    /// `offset + amplitude · wave(omega_rad_s · t + phase_rad)`.
    pub fn eval(&self, t_s: f64) -> f64 {
        let arg = self.omega_rad_s * t_s + self.phase_rad;
        let w = match self.wave {
            Wave::Sin => arg.sin(),
            Wave::Cos => arg.cos(),
        };
        self.offset + self.amplitude * w
    }
}

/// sign(x) with sign(0) = 0 (unlike `f64::signum`, which gives ±1 for ±0).
pub fn sign(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// The static kinematics z(u, t) of eq. (1). Pure: no state, no noise.
#[derive(Debug, Clone, PartialEq)]
pub struct FinModel {
    s_mm: f64,
    l_mm: f64,
    f: FnSpec,
    f_theta: FnSpec,
    f_psi: FnSpec,
    f_s1: FnSpec,
    f_s2: FnSpec,
}

impl FinModel {
    /// The model with these parameters (the config's `[plant]`).
    pub fn new(cfg: &FinParams) -> Self {
        Self {
            s_mm: cfg.s_mm,
            l_mm: cfg.l_mm,
            f: cfg.f_mm,
            f_theta: cfg.f_theta_deg,
            f_psi: cfg.f_psi_deg,
            f_s1: cfg.f_s1_mm,
            f_s2: cfg.f_s2_mm,
        }
    }

    /// f(t) in mm, the disturbance term of eq. (1).
    pub fn f_mm(&self, t_s: f64) -> f64 {
        self.f.eval(t_s)
    }

    /// z̄ of eq. (1) at the point `s_mm` for input magnitude `a_v = |u|` at time t, in mm.
    pub fn z_bar_mm_at(&self, s_mm: f64, a_v: f64, t_s: f64) -> f64 {
        let l = self.l_mm;
        let theta = (self.f_theta.eval(t_s) * a_v).to_radians(); // eq. (2)
        let psi = (180.0 + self.f_psi.eval(t_s) * a_v).to_radians(); // eq. (3)
        let s1 = self.f_s1.eval(t_s) * a_v; // eq. (4)
        let s2 = self.f_s2.eval(t_s) * a_v; // eq. (5)
        if s_mm < l {
            (s_mm + s1 * s_mm / l) * theta.sin()
        } else if s_mm < 2.0 * l {
            (l + s1) * theta.sin() + (s_mm - l) * (1.0 + s2 / l) * (psi - theta).sin()
        } else {
            (l + s1) * theta.sin() + (s_mm - l + s2) * (psi - theta).sin()
        }
    }

    /// z(u, t) of eq. (1) at the configured point, in mm.
    pub fn z_mm(&self, u_v: f64, t_s: f64) -> f64 {
        self.z_mm_at(self.s_mm, u_v, t_s)
    }

    /// z(u, t) of eq. (1) at an arbitrary point `s_mm` on the fin, in mm.
    pub fn z_mm_at(&self, s_mm: f64, u_v: f64, t_s: f64) -> f64 {
        self.f_mm(t_s) + sign(u_v) * self.z_bar_mm_at(s_mm, u_v.abs(), t_s)
    }
}

/// The time of sample k: `t_k = k · period_s`. Every process computes sample times with this
/// one formula so that their floating-point values agree bit for bit.
pub fn sample_time_s(k: u64, period_s: f64) -> f64 {
    k as f64 * period_s
}

/// One output of the plant at sample k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantOutput {
    /// Sample index.
    pub k: u64,
    /// Model time t_k = k·period in seconds.
    pub t_s: f64,
    /// True position z(u_eff, t_k) in mm, now (not delayed).
    pub z_mm: f64,
    /// Measured position: the true position `delay_steps` steps ago, plus noise, in mm.
    pub y_mm: f64,
    /// Effective input driving the model at t_k, in volts.
    pub u_eff_v: f64,
}

/// The number of whole model steps a dead time of `delay_s` holds the measurement back:
/// the measurement at t_k is the output of the last step at or before t_k − delay_s, step
/// `k − ⌈delay_s / step_s⌉` (a 1 ns tolerance keeps a delay of exactly n steps at n).
pub fn delay_steps(delay_s: f64, step_s: f64) -> usize {
    if delay_s <= 0.0 {
        return 0;
    }
    (delay_s / step_s - 1e-9 / step_s).ceil().max(0.0) as usize
}

/// The fin advanced over fixed periods: the model plus the optional first-order actuator lag,
/// the measurement dead time and seeded Gaussian measurement noise. `finstack sim` and the
/// lockstep plant emulator both drive exactly this type, which is what makes their
/// trajectories bit-identical.
#[derive(Debug, Clone)]
pub struct FinPlant {
    model: FinModel,
    period_s: f64,
    /// `exp(−h/τ)`, or `None` for the static model (τ = 0).
    lag_decay: Option<f64>,
    noise: Option<(ChaCha8Rng, Normal<f64>)>,
    k: u64,
    u_eff_v: f64,
    /// The true outputs of the last `delay_steps + 1` steps, a ring indexed by k mod its
    /// length; sized once in [`FinPlant::new`], so a step never allocates.
    history: Vec<f64>,
    /// Whether `history` holds a step's output yet (a plant holds its first output until
    /// the dead time has passed).
    primed: bool,
}

impl FinPlant {
    /// A plant at k = 0 with zero input, advanced in steps of `period_s`.
    pub fn new(cfg: &FinParams, period_s: f64) -> Self {
        let lag_decay = (cfg.actuator_lag_s > 0.0).then(|| (-period_s / cfg.actuator_lag_s).exp());
        let noise = (cfg.noise_std_mm > 0.0).then(|| {
            let normal = Normal::new(0.0, cfg.noise_std_mm).expect("validated noise_std_mm");
            (ChaCha8Rng::seed_from_u64(cfg.seed), normal)
        });
        let history = vec![0.0; delay_steps(cfg.delay_s, period_s) + 1];
        Self { model: FinModel::new(cfg), period_s, lag_decay, noise, k: 0, u_eff_v: 0.0, history, primed: false }
    }

    /// The model this plant evaluates.
    pub fn model(&self) -> &FinModel {
        &self.model
    }

    /// The current sample index.
    pub fn k(&self) -> u64 {
        self.k
    }

    /// The measurement's dead time in whole steps.
    pub fn delay_steps(&self) -> usize {
        self.history.len() - 1
    }

    /// Moves the model clock to sample `k` (keeping the input state): a plant joining a
    /// running controller. Its measurement history starts again at k.
    pub fn jump_to(&mut self, k: u64) {
        self.k = k;
        self.primed = false;
    }

    /// Measures the output at the current sample (draws noise when enabled). Calling it
    /// again at the same sample measures the same delayed position.
    pub fn output(&mut self) -> PlantOutput {
        let t_s = sample_time_s(self.k, self.period_s);
        let z_mm = self.model.z_mm(self.u_eff_v, t_s);
        let delayed_mm = self.delayed(z_mm);
        let y_mm = match &mut self.noise {
            Some((rng, normal)) => delayed_mm + normal.sample(rng),
            None => delayed_mm,
        };
        PlantOutput { k: self.k, t_s, z_mm, y_mm, u_eff_v: self.u_eff_v }
    }

    /// Records step k's true output and returns step k − d's, d = `delay_steps` (the first
    /// recorded output while fewer than d steps have passed). With the ring's length d + 1,
    /// step k − d sits in the slot after step k's.
    fn delayed(&mut self, z_mm: f64) -> f64 {
        let n = self.history.len() as u64;
        if n == 1 {
            return z_mm;
        }
        if !self.primed {
            self.history.fill(z_mm);
            self.primed = true;
        }
        self.history[(self.k % n) as usize] = z_mm;
        self.history[((self.k + 1) % n) as usize]
    }

    /// Applies `u_v` over one period (held constant, through the lag when configured) and
    /// returns the output at the next sample: `u_eff(t+h) = u + (u_eff(t) − u)·exp(−h/τ)`.
    pub fn advance(&mut self, u_v: f64) -> PlantOutput {
        self.u_eff_v = match self.lag_decay {
            Some(decay) => u_v + (self.u_eff_v - u_v) * decay,
            None => u_v,
        };
        self.k += 1;
        self.output()
    }
}
