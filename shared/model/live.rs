//! Live parameters: what a lab may change while the fin moves (`finstack set`, the config's
//! `[[schedule]]`), the rule each value must keep, and how a change is applied at a cycle
//! boundary without a kick.
//!
//! The live parameters are the controller's gains and limits and the sine reference's
//! amplitude, frequency and offset ([`LiveParam::ALL`]). "Bumpless" means, per parameter:
//! - **k, b0, α, δ, u_max, amplitude, offset** enter the command (or z_d) directly, so a step
//!   in them would step u. They ramp: the value used moves linearly from the old value to
//!   the new one over `ramp_cycles` cycles (the change's own cycle included), so each
//!   cycle's command moves by at most 1/`ramp_cycles` of the jump the change would make.
//! - **ξ1, ξ2** only enter the observer's update, never the command of the cycle they are
//!   applied in: they take effect at once, and the observer keeps its estimates.
//! - **frequency** takes effect at once with the sine's phase kept continuous at t_k: z_d
//!   does not jump, only its slope changes.
//!
//! In every case the observer state (ẑ1, ẑ2) is kept: nothing is reset by a change.
//!
//! ```
//! use finstack_model::live::{LiveParam, ParamChange};
//! use finstack_model::cycle::FinControl;
//! use finstack_model::params::AdrcGains;
//! use finstack_model::reference::Reference;
//! let mut fc = FinControl::new(&AdrcGains::default(), Reference::sine(70.0, 0.2, 0.0, 0.0), 0.01, 4);
//! fc.apply(10, &[ParamChange { param: LiveParam::K, value: 90.0 }], |_| {}).unwrap();
//! fc.begin_cycle(10, |_| {});
//! assert_eq!(fc.value(LiveParam::K), 60.0); // 50 → 90 over 4 cycles: a quarter at k = 10
//! fc.begin_cycle(13, |_| {});
//! assert_eq!(fc.value(LiveParam::K), 90.0);
//! ```

use crate::fin_model::sample_time_s;
use crate::params::{AdrcGains, STEP_TIME_EPS_S};
use crate::reference::Reference;

/// The first cycle k with `k·period_s >= t_s − 1e-9` (the rule of a step reference's steps):
/// where a change scheduled at `t_s` is applied.
pub fn first_cycle_at(t_s: f64, period_s: f64) -> u64 {
    let mut k = ((t_s - STEP_TIME_EPS_S) / period_s).ceil().max(0.0) as u64;
    while k > 0 && sample_time_s(k - 1, period_s) >= t_s - STEP_TIME_EPS_S {
        k -= 1;
    }
    while sample_time_s(k, period_s) < t_s - STEP_TIME_EPS_S {
        k += 1;
    }
    k
}

/// One live parameter, named by its config key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LiveParam {
    /// `controller.k`: the NLEF gain.
    K,
    /// `controller.b0`: the input gain (observer and feedback).
    B0,
    /// `controller.xi1`: observer gain ξ1.
    Xi1,
    /// `controller.xi2`: observer gain ξ2.
    Xi2,
    /// `controller.alpha`: the fal exponent.
    Alpha,
    /// `controller.delta`: the fal linear band.
    Delta,
    /// `controller.u_max_v`: the command's saturation.
    UMaxV,
    /// `reference.amplitude_mm` (sine references).
    AmplitudeMm,
    /// `reference.frequency_hz` (sine references).
    FrequencyHz,
    /// `reference.offset_mm` (sine references).
    OffsetMm,
}

/// How many live parameters there are.
pub const LIVE_PARAMS: usize = 10;

impl LiveParam {
    /// Every live parameter, in code order.
    pub const ALL: [LiveParam; LIVE_PARAMS] = [
        LiveParam::K,
        LiveParam::B0,
        LiveParam::Xi1,
        LiveParam::Xi2,
        LiveParam::Alpha,
        LiveParam::Delta,
        LiveParam::UMaxV,
        LiveParam::AmplitudeMm,
        LiveParam::FrequencyHz,
        LiveParam::OffsetMm,
    ];

    /// The config key, e.g. `controller.k`.
    pub const fn key(self) -> &'static str {
        match self {
            LiveParam::K => "controller.k",
            LiveParam::B0 => "controller.b0",
            LiveParam::Xi1 => "controller.xi1",
            LiveParam::Xi2 => "controller.xi2",
            LiveParam::Alpha => "controller.alpha",
            LiveParam::Delta => "controller.delta",
            LiveParam::UMaxV => "controller.u_max_v",
            LiveParam::AmplitudeMm => "reference.amplitude_mm",
            LiveParam::FrequencyHz => "reference.frequency_hz",
            LiveParam::OffsetMm => "reference.offset_mm",
        }
    }

    /// The parameter of config key `key`, if it is live.
    pub fn from_key(key: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.key() == key)
    }

    /// Its code on the wire (1..=[`LIVE_PARAMS`]).
    pub const fn code(self) -> u32 {
        self as u32 + 1
    }

    /// The parameter of wire code `code`.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.get((code as usize).checked_sub(1)?).copied()
    }

    /// Its index in [`LiveParam::ALL`].
    const fn index(self) -> usize {
        self as usize
    }

    /// Whether it belongs to the reference (live for a sine reference only).
    pub const fn is_reference(self) -> bool {
        matches!(self, LiveParam::AmplitudeMm | LiveParam::FrequencyHz | LiveParam::OffsetMm)
    }

    /// Whether a change ramps (it enters the command or z_d directly), or takes effect at once.
    pub const fn ramps(self) -> bool {
        !matches!(self, LiveParam::Xi1 | LiveParam::Xi2 | LiveParam::FrequencyHz)
    }

    /// The config's rule for this parameter's value, as the config states it; the config's
    /// validation and the controller's both use this.
    pub fn check(self, value: f64) -> Result<(), &'static str> {
        if !value.is_finite() {
            return Err("must be a finite number");
        }
        let ok = match self {
            LiveParam::Alpha => value > 0.0 && value < 1.0,
            p if p.is_reference() => true,
            _ => value > 0.0,
        };
        if ok {
            Ok(())
        } else {
            Err(self.rule())
        }
    }

    /// The range rule in words (finiteness aside).
    pub const fn rule(self) -> &'static str {
        match self {
            LiveParam::K => "must satisfy k > 0",
            LiveParam::B0 => "must satisfy b0 > 0",
            LiveParam::Xi1 => "must satisfy xi1 > 0",
            LiveParam::Xi2 => "must satisfy xi2 > 0",
            LiveParam::Alpha => "must satisfy 0 < alpha < 1",
            LiveParam::Delta => "must satisfy delta > 0",
            LiveParam::UMaxV => "must satisfy u_max_v > 0",
            LiveParam::AmplitudeMm | LiveParam::FrequencyHz | LiveParam::OffsetMm => "must be a finite number",
        }
    }
}

impl serde::Serialize for LiveParam {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.key())
    }
}

impl<'de> serde::Deserialize<'de> for LiveParam {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let key = <std::borrow::Cow<'de, str> as serde::Deserialize>::deserialize(d)?;
        LiveParam::from_key(&key).ok_or_else(|| serde::de::Error::custom(format!("{key:?} is not a live parameter")))
    }
}

impl std::fmt::Display for LiveParam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.key())
    }
}

/// One requested change: a parameter and its new value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamChange {
    /// Which parameter.
    pub param: LiveParam,
    /// The new value.
    pub value: f64,
}

/// Where an applied change came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChangeOrigin {
    /// The config's `[[schedule]]`.
    Schedule,
    /// An operator's `finstack set`.
    Operator,
    /// A restarted controller taking over the values its predecessor ran with (at once).
    Resumed,
}

/// A change as it was applied: at cycle `k`, from the value in use to `to`, over
/// `ramp_cycles` cycles (1: at once).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AppliedChange {
    /// The cycle it was applied at (its first cycle).
    pub k: u64,
    /// Which parameter.
    pub param: LiveParam,
    /// The value in use before it.
    pub from: f64,
    /// The new value.
    pub to: f64,
    /// Cycles from `from` to `to`, the first included.
    pub ramp_cycles: u64,
    /// Where it came from.
    pub origin: ChangeOrigin,
}

/// Why a change was refused: nothing of the request is applied.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LiveError {
    /// The value breaks the parameter's config rule.
    #[error("{param} = {value}: {rule}")]
    Rule {
        /// The parameter.
        param: LiveParam,
        /// The value asked for.
        value: f64,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// A reference parameter for a reference that is not a sine.
    #[error("{param} is live only for a sine reference")]
    NotASine {
        /// The parameter.
        param: LiveParam,
    },
}

impl LiveError {
    /// The parameter refused.
    pub fn param(&self) -> LiveParam {
        match *self {
            LiveError::Rule { param, .. } | LiveError::NotASine { param } => param,
        }
    }
}

/// A ramp in flight: value `from + (to − from)·(k − k0 + 1)/cycles`, `to` from
/// `k0 + cycles − 1` on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Ramp {
    pub(crate) k0: u64,
    pub(crate) from: f64,
    pub(crate) to: f64,
    pub(crate) cycles: u64,
}

impl Ramp {
    /// The value at cycle `k` and whether the ramp is over.
    pub(crate) fn at(&self, k: u64) -> (f64, bool) {
        let step = k.saturating_sub(self.k0) + 1;
        if step >= self.cycles {
            (self.to, true)
        } else {
            (self.from + (self.to - self.from) * (step as f64 / self.cycles as f64), false)
        }
    }
}

/// A parameter's value in `gains` or `reference` (NaN for a reference parameter of a
/// reference that is not a sine).
pub(crate) fn read(param: LiveParam, gains: &AdrcGains, reference: &Reference) -> f64 {
    match param {
        LiveParam::K => gains.k,
        LiveParam::B0 => gains.b0,
        LiveParam::Xi1 => gains.xi1,
        LiveParam::Xi2 => gains.xi2,
        LiveParam::Alpha => gains.alpha,
        LiveParam::Delta => gains.delta,
        LiveParam::UMaxV => gains.u_max_v,
        LiveParam::AmplitudeMm | LiveParam::FrequencyHz | LiveParam::OffsetMm => match reference {
            Reference::Sine { amplitude_mm, omega_rad_s, offset_mm, .. } => match param {
                LiveParam::AmplitudeMm => *amplitude_mm,
                LiveParam::FrequencyHz => omega_rad_s / (2.0 * std::f64::consts::PI),
                _ => *offset_mm,
            },
            _ => f64::NAN,
        },
    }
}

/// Writes a parameter's value into `gains` or `reference`; a frequency keeps the sine's
/// phase continuous at `t_s`.
pub(crate) fn write(param: LiveParam, value: f64, t_s: f64, gains: &mut AdrcGains, reference: &mut Reference) {
    match param {
        LiveParam::K => gains.k = value,
        LiveParam::B0 => gains.b0 = value,
        LiveParam::Xi1 => gains.xi1 = value,
        LiveParam::Xi2 => gains.xi2 = value,
        LiveParam::Alpha => gains.alpha = value,
        LiveParam::Delta => gains.delta = value,
        LiveParam::UMaxV => gains.u_max_v = value,
        LiveParam::AmplitudeMm | LiveParam::FrequencyHz | LiveParam::OffsetMm => {
            if let Reference::Sine { amplitude_mm, omega_rad_s, phase_rad, offset_mm } = reference {
                match param {
                    LiveParam::AmplitudeMm => *amplitude_mm = value,
                    LiveParam::FrequencyHz => {
                        let omega = 2.0 * std::f64::consts::PI * value;
                        *phase_rad += (*omega_rad_s - omega) * t_s;
                        *omega_rad_s = omega;
                    }
                    _ => *offset_mm = value,
                }
            }
        }
    }
}

/// The ramps of one fin, one slot per parameter.
pub(crate) type Ramps = [Option<Ramp>; LIVE_PARAMS];

/// The slot of `param` in [`Ramps`].
pub(crate) const fn slot(param: LiveParam) -> usize {
    param.index()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_codes_round_trip_for_every_parameter() {
        for p in LiveParam::ALL {
            assert_eq!(LiveParam::from_key(p.key()), Some(p));
            assert_eq!(LiveParam::from_code(p.code()), Some(p));
        }
        assert_eq!(LiveParam::from_code(0), None);
        assert_eq!(LiveParam::from_code(LIVE_PARAMS as u32 + 1), None);
        assert_eq!(LiveParam::from_key("controller.stale_after_periods"), None);
    }

    #[test]
    fn rules_are_the_configs() {
        assert_eq!(LiveParam::K.check(0.0), Err("must satisfy k > 0"));
        assert_eq!(LiveParam::Alpha.check(1.0), Err("must satisfy 0 < alpha < 1"));
        assert_eq!(LiveParam::Alpha.check(0.5), Ok(()));
        assert_eq!(LiveParam::OffsetMm.check(-20.0), Ok(()));
        assert_eq!(LiveParam::B0.check(f64::NAN), Err("must be a finite number"));
    }

    #[test]
    fn a_scheduled_time_maps_to_the_steps_rule() {
        assert_eq!(first_cycle_at(0.0, 0.01), 0);
        assert_eq!(first_cycle_at(5.0, 0.01), 500);
        assert_eq!(first_cycle_at(5.001, 0.01), 501);
        assert_eq!(first_cycle_at(0.3, 0.1), 3); // 3·0.1 = 0.30000000000000004 ≥ 0.3
        let steps = Reference::Steps(vec![(0.0, 0.0), (0.7, 1.0)]);
        let k = first_cycle_at(0.7, 0.1);
        assert_eq!((steps.at_sample(k - 1, 0.1), steps.at_sample(k, 0.1)), (0.0, 1.0));
    }

    #[test]
    fn a_ramp_reaches_its_target_exactly_on_its_last_cycle() {
        let r = Ramp { k0: 100, from: 50.0, to: 60.0, cycles: 4 };
        assert_eq!(r.at(100), (52.5, false));
        assert_eq!(r.at(102), (57.5, false));
        assert_eq!(r.at(103), (60.0, true));
        assert_eq!(r.at(500), (60.0, true));
        let at_once = Ramp { cycles: 1, ..r };
        assert_eq!(at_once.at(100), (60.0, true));
    }

    #[test]
    fn a_frequency_change_keeps_the_sine_continuous() {
        let mut reference = Reference::sine(70.0, 0.2, 0.3, 5.0);
        let mut gains = AdrcGains::default();
        let (k, h) = (337, 0.01);
        let before = reference.at_sample(k, h);
        write(LiveParam::FrequencyHz, 0.5, crate::fin_model::sample_time_s(k, h), &mut gains, &mut reference);
        assert!((reference.at_sample(k, h) - before).abs() < 1e-9);
        assert!((read(LiveParam::FrequencyHz, &gains, &reference) - 0.5).abs() < 1e-12);
        // ... and the sine then runs at the new frequency: one period (2 s) later, the same z_d.
        assert!((reference.at_sample(k + 200, h) - before).abs() < 1e-9);
    }
}
