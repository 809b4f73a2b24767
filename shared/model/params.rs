//! The model's own parameters: the controller's gains, the fin's geometry and its five
//! model functions. The config's sections (`finstack-config`) hold these values with the
//! process settings around them and hand them over ([`AdrcGains`], [`FinParams`]); the math
//! never sees a TOML schema.

use serde::{Deserialize, Serialize};

/// Tolerance applied when deciding whether a step reference has taken effect at sample k:
/// a step at `t_s` is active from the first k with `k·period_s >= t_s − STEP_TIME_EPS_S`.
pub const STEP_TIME_EPS_S: f64 = 1e-9;

/// Observer discretisation (DESIGN.md §5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Discretization {
    /// Forward Euler, as the paper's figures are reproduced with.
    #[default]
    Euler,
    /// Exact zero-order hold of the continuous observer.
    Zoh,
}

/// The waveform of one model function.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Wave {
    /// sin
    #[default]
    Sin,
    /// cos
    Cos,
}

/// One of the paper's five "unknown continuous nonlinear functions":
/// `offset + amplitude · wave(omega_rad_s · t + phase_rad)`. Every field defaults to 0 and
/// `wave` to `sin`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FnSpec {
    /// Constant term.
    pub offset: f64,
    /// Amplitude of the wave term.
    pub amplitude: f64,
    /// `sin` or `cos`.
    pub wave: Wave,
    /// Angular frequency in rad/s (0 makes the function constant).
    pub omega_rad_s: f64,
    /// Phase in radians.
    pub phase_rad: f64,
}

impl FnSpec {
    /// A wave with no offset and no time dependence: `amplitude · wave(phase_rad)`, the form
    /// in which the paper prints its first scenario's functions.
    pub const fn literal(amplitude: f64, wave: Wave, phase_rad: f64) -> Self {
        Self { offset: 0.0, amplitude, wave, omega_rad_s: 0.0, phase_rad }
    }

    /// A constant function.
    pub const fn constant(offset: f64) -> Self {
        Self { offset, amplitude: 0.0, wave: Wave::Sin, omega_rad_s: 0.0, phase_rad: 0.0 }
    }
}

/// The ESO + NLEF gains (paper eqs. 9, 20, 21); the default is the paper's Table 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdrcGains {
    /// Observer gain ξ1 in 1/s (> 0).
    pub xi1: f64,
    /// Observer gain ξ2 in 1/s² (> 0).
    pub xi2: f64,
    /// Feedback gain k (> 0).
    pub k: f64,
    /// fal exponent α (0 < α < 1).
    pub alpha: f64,
    /// fal linear-band half-width δ in mm (> 0).
    pub delta: f64,
    /// Rough input gain b0 in mm/(V·s) (> 0).
    pub b0: f64,
    /// Command saturation |u| ≤ u_max_v in volts (> 0).
    pub u_max_v: f64,
    /// How the observer is discretised.
    pub discretization: Discretization,
}

impl Default for AdrcGains {
    fn default() -> Self {
        // Paper Table 1.
        Self {
            xi1: 10.0,
            xi2: 2000.0,
            k: 50.0,
            alpha: 0.75,
            delta: 0.01,
            b0: 8000.0,
            u_max_v: 10.0,
            discretization: Discretization::Euler,
        }
    }
}

/// The fin's kinematic model (paper eqs. 1–5) and what the emulated plant adds to it: the
/// actuator lag, the measurement dead time and the sensor noise. The default is the paper's first simulation (§V).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FinParams {
    /// Point on the fin, mm from its root (paper: 105).
    pub s_mm: f64,
    /// Rod length L in mm (paper: 35).
    pub l_mm: f64,
    /// First-order actuator lag τ in seconds; 0 is the paper's static model.
    pub actuator_lag_s: f64,
    /// Measurement dead time in seconds (DESIGN.md §4): the measurement published at t_k is
    /// the model's output at t_k − delay_s, held between the model's own steps; 0 is the
    /// paper's model.
    pub delay_s: f64,
    /// Standard deviation of Gaussian measurement noise in mm; 0 disables it.
    pub noise_std_mm: f64,
    /// Seed of the noise generator.
    pub seed: u64,
    /// f(t) in mm: disturbance and unmodelled dynamics.
    pub f_mm: FnSpec,
    /// f_θ(t) in degrees per volt.
    pub f_theta_deg: FnSpec,
    /// f_ψ(t) in degrees per volt.
    pub f_psi_deg: FnSpec,
    /// f_s1(t) in mm per volt.
    pub f_s1_mm: FnSpec,
    /// f_s2(t) in mm per volt.
    pub f_s2_mm: FnSpec,
}

impl Default for FinParams {
    fn default() -> Self {
        use std::f64::consts::PI;
        // Paper §V, first simulation, taken literally (DESIGN.md §4).
        Self {
            s_mm: 105.0,
            l_mm: 35.0,
            actuator_lag_s: 0.0,
            delay_s: 0.0,
            noise_std_mm: 0.0,
            seed: 1,
            f_mm: FnSpec::literal(4.0, Wave::Cos, 0.8 * PI),
            f_theta_deg: FnSpec::literal(40.0, Wave::Sin, 0.4 * PI),
            f_psi_deg: FnSpec::literal(-20.0, Wave::Sin, 0.4 * PI),
            f_s1_mm: FnSpec::literal(-3.5, Wave::Sin, 0.4 * PI),
            f_s2_mm: FnSpec::literal(-3.5, Wave::Sin, 0.4 * PI),
        }
    }
}
