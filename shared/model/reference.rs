//! The desired output z_d(t) (paper §V: the 0.2 Hz 70 mm sine, and the steps of eq. 31).
//!
//! ```
//! use finstack_model::reference::Reference;
//! let steps = Reference::Steps(vec![(0.0, 35.0), (3.0, 70.0)]);
//! assert_eq!(steps.at_sample(299, 0.01), 35.0);
//! assert_eq!(steps.at_sample(300, 0.01), 70.0); // 300·0.01 ≥ 3 − 1e-9
//! ```

use crate::fin_model::sample_time_s;
use crate::params::STEP_TIME_EPS_S;
use crate::reference_table::Table;

/// z_d(t) in mm, evaluated at sample times.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// `offset + amplitude · sin(2π·f·t + phase)`.
    Sine {
        /// mm
        amplitude_mm: f64,
        /// rad/s (2π·frequency_hz)
        omega_rad_s: f64,
        /// rad
        phase_rad: f64,
        /// mm
        offset_mm: f64,
    },
    /// Piecewise constant, `(t_s, z_mm)` sorted by time, the first at 0.
    Steps(Vec<(f64, f64)>),
    /// Rows of a table (a reference file), linear or held between rows, held or repeated
    /// after the last ([`Table`]).
    Table(Table),
    /// A linear sweep from `f0_hz` to `f1_hz` over `sweep_s`, for identifying a fin
    /// ([`Chirp`]).
    Chirp(Chirp),
}

/// An identification experiment's reference: `offset + A·w(t)·sin φ(t)` with the linear
/// sweep `φ(t) = 2π·(f0·t + (f1 − f0)·t²/(2T))` over T = `sweep_s` (held at f1 after it), and
/// the fade-in `w(t) = sin²(π·t/(2·t_w))` over t_w, one period of f0 but at most a quarter of
/// the sweep (`w = 1` after it). So z_d starts at the offset with zero slope (w(0) = w'(0) = 0):
/// the fin is not kicked at t = 0, and every frequency between f0 and f1 is visited once.
///
/// ```
/// use finstack_model::reference::{Chirp, Reference};
/// let c = Reference::Chirp(Chirp { amplitude_mm: 40.0, f0_hz: 0.1, f1_hz: 2.0, offset_mm: 5.0, sweep_s: 40.0 });
/// assert_eq!(c.at_sample(0, 0.01), 5.0);
/// assert!((c.at_sample(1, 0.01) - 5.0).abs() < 1e-3); // zero slope at t = 0
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chirp {
    /// Amplitude A, mm.
    pub amplitude_mm: f64,
    /// The sweep's first frequency, Hz (> 0).
    pub f0_hz: f64,
    /// Its last frequency, Hz (> 0).
    pub f1_hz: f64,
    /// Offset, mm.
    pub offset_mm: f64,
    /// The sweep's length T, s (> 0).
    pub sweep_s: f64,
}

impl Chirp {
    /// The fade-in's length t_w: one period of f0, at most a quarter of the sweep.
    pub fn fade_in_s(&self) -> f64 {
        (1.0 / self.f0_hz).min(self.sweep_s / 4.0)
    }

    /// z_d(t), mm.
    pub fn at(&self, t_s: f64) -> f64 {
        use std::f64::consts::PI;
        let sweep = self.sweep_s;
        let phase = if t_s <= sweep {
            2.0 * PI * (self.f0_hz * t_s + (self.f1_hz - self.f0_hz) * t_s * t_s / (2.0 * sweep))
        } else {
            2.0 * PI * ((self.f0_hz + self.f1_hz) * sweep / 2.0 + self.f1_hz * (t_s - sweep))
        };
        let fade = self.fade_in_s();
        let w = if t_s < fade { (PI * t_s / (2.0 * fade)).sin().powi(2) } else { 1.0 };
        self.offset_mm + self.amplitude_mm * w * phase.sin()
    }
}

/// One step of a step reference, as the metrics evaluate it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// When the step is commanded, s.
    pub t_s: f64,
    /// Its target, mm.
    pub target_mm: f64,
}

impl Reference {
    /// `offset_mm + amplitude_mm · sin(2π · frequency_hz · t + phase_rad)`.
    pub fn sine(amplitude_mm: f64, frequency_hz: f64, phase_rad: f64, offset_mm: f64) -> Self {
        Reference::Sine { amplitude_mm, omega_rad_s: 2.0 * std::f64::consts::PI * frequency_hz, phase_rad, offset_mm }
    }

    /// z_d at sample k, t_k = k·period_s. A step at t_s takes effect at the first sample with
    /// `k·period_s >= t_s − 1e-9`.
    pub fn at_sample(&self, k: u64, period_s: f64) -> f64 {
        let t = sample_time_s(k, period_s);
        match self {
            Reference::Sine { amplitude_mm, omega_rad_s, phase_rad, offset_mm } => {
                offset_mm + amplitude_mm * (omega_rad_s * t + phase_rad).sin()
            }
            Reference::Steps(steps) => {
                steps.iter().take_while(|(ts, _)| t >= ts - STEP_TIME_EPS_S).last().map_or(steps[0].1, |(_, z)| *z)
            }
            Reference::Table(table) => table.at(t),
            Reference::Chirp(chirp) => chirp.at(t),
        }
    }

    /// The steps, for a step reference; empty for a sine or a table.
    pub fn steps(&self) -> Vec<Step> {
        match self {
            Reference::Sine { .. } | Reference::Table(_) | Reference::Chirp(_) => Vec::new(),
            Reference::Steps(s) => s.iter().map(|&(t_s, target_mm)| Step { t_s, target_mm }).collect(),
        }
    }
}
