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
        }
    }

    /// The steps, for a step reference; empty for a sine or a table.
    pub fn steps(&self) -> Vec<Step> {
        match self {
            Reference::Sine { .. } | Reference::Table(_) => Vec::new(),
            Reference::Steps(s) => s.iter().map(|&(t_s, target_mm)| Step { t_s, target_mm }).collect(),
        }
    }
}
