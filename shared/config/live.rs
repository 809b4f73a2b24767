//! Live parameters in the config: `[[schedule]]`, changes at fixed times that the controller
//! makes exactly as it makes `finstack set`'s (`finstack_model::live`), so that `finstack run`
//! stays byte-equal to `finstack sim` with changes in the middle; and the check of a
//! `finstack set` against the config's own rules ([`Config::with_live_changes`]).
//!
//! ```toml
//! [[schedule]]
//! t_s = 5.0            # applied at the first cycle with k·period_s >= t_s (− 1e-9)
//! controller.k = 60.0  # any live parameter, by its config key
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use finstack_model::live::{first_cycle_at, LiveParam, ParamChange};

use crate::validator::Validator;
use crate::{Config, ConfigError, FieldError, ReferenceConfig};

/// One `[[schedule]]` entry: at `t_s`, these parameters take these values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleEntry {
    /// When, s from the start of the run: the first cycle with k·period_s ≥ t_s.
    pub t_s: f64,
    /// Only this fin (default: every fin of the stack).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fin: Option<u32>,
    /// `controller.<key> = value`: live controller parameters.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub controller: BTreeMap<String, f64>,
    /// `reference.<key> = value`: live reference parameters (sine references).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub reference: BTreeMap<String, f64>,
}

impl ScheduleEntry {
    /// Its `(config key, value)` pairs, controller first, each section's in key order.
    pub fn assignments(&self) -> impl Iterator<Item = (String, f64)> + '_ {
        self.controller
            .iter()
            .map(|(key, value)| (format!("controller.{key}"), *value))
            .chain(self.reference.iter().map(|(key, value)| (format!("reference.{key}"), *value)))
    }

    /// Its changes (the keys that are live parameters; validation refuses the others).
    pub fn changes(&self) -> Vec<ParamChange> {
        self.assignments()
            .filter_map(|(key, value)| LiveParam::from_key(&key).map(|param| ParamChange { param, value }))
            .collect()
    }
}

/// Checks every entry: its time within the run, its fin one of the stack's, each key a live
/// parameter whose value keeps the config's rule, and a reference key only for a sine.
pub(crate) fn check(
    v: &mut Validator,
    schedule: &[ScheduleEntry],
    duration_s: f64,
    fin_ids: &[u32],
    reference: &ReferenceConfig,
) {
    for (i, entry) in schedule.iter().enumerate() {
        let field = |name: &str| format!("schedule[{i}].{name}");
        if v.finite(&field("t_s"), entry.t_s) && !(entry.t_s >= 0.0 && entry.t_s <= duration_s) {
            v.push(
                &field("t_s"),
                &entry.t_s.to_string(),
                &format!("must satisfy 0 <= t_s <= loop.duration_s ({duration_s})"),
            );
        }
        if let Some(fin) = entry.fin {
            if !fin_ids.contains(&fin) {
                v.push(&field("fin"), &fin.to_string(), &format!("must be one of the stack's fins {fin_ids:?}"));
            }
        }
        let mut any = false;
        for (key, value) in entry.assignments() {
            any = true;
            let Some(param) = LiveParam::from_key(&key) else {
                let live: Vec<&str> = LiveParam::ALL.iter().map(|p| p.key()).collect();
                v.push(
                    &field(&key),
                    &value.to_string(),
                    &format!("is not a live parameter (live: {})", live.join(", ")),
                );
                continue;
            };
            if let Err(rule) = param.check(value) {
                v.push(&field(&key), &value.to_string(), rule);
            } else if param.is_reference() && !matches!(reference, ReferenceConfig::Sine { .. }) {
                v.push(
                    &field(&key),
                    &value.to_string(),
                    "is live only for a sine reference (reference.kind = \"sine\")",
                );
            }
        }
        if !any {
            v.push(&format!("schedule[{i}]"), "{}", "must set at least one live parameter, e.g. controller.k = 60.0");
        }
    }
}

/// Fin `fin`'s scheduled changes as `(k, change)`, k the first cycle at or after each t_s.
pub(crate) fn for_fin(schedule: &[ScheduleEntry], fin: u32, period_s: f64) -> Vec<(u64, ParamChange)> {
    schedule
        .iter()
        .filter(|e| e.fin.is_none_or(|f| f == fin))
        .flat_map(|e| {
            let k = first_cycle_at(e.t_s, period_s);
            e.changes().into_iter().map(move |c| (k, c))
        })
        .collect()
}

/// Parses one `key=value` of `finstack set` (e.g. `controller.k=60`): the key must be a live
/// parameter and the value a number; the value's rule is checked with the config's.
pub fn parse_assignment(text: &str) -> Result<ParamChange, FieldError> {
    let err = |field: &str, value: &str, rule: String| FieldError { field: field.into(), value: value.into(), rule };
    let Some((key, value)) = text.split_once('=') else {
        return Err(err(text, "", "must be written key=value, e.g. controller.k=60".into()));
    };
    let (key, value) = (key.trim(), value.trim());
    let Some(param) = LiveParam::from_key(key) else {
        let live: Vec<&str> = LiveParam::ALL.iter().map(|p| p.key()).collect();
        return Err(err(key, value, format!("is not a live parameter (live: {})", live.join(", "))));
    };
    let number: f64 = value.parse().map_err(|_| err(key, value, "must be a number".into()))?;
    Ok(ParamChange { param, value: number })
}

impl Config {
    /// This config with `changes` made, checked by every rule of [`Config::validate`]: what
    /// `finstack set` would leave the controller running with. A reference parameter of a
    /// reference that is not a sine is refused too.
    pub fn with_live_changes(&self, changes: &[ParamChange]) -> Result<Config, ConfigError> {
        let mut cfg = self.clone();
        let mut v = Validator::default();
        for c in changes {
            let c_ = &mut cfg.controller;
            match c.param {
                LiveParam::K => c_.k = c.value,
                LiveParam::B0 => c_.b0 = c.value,
                LiveParam::Xi1 => c_.xi1 = c.value,
                LiveParam::Xi2 => c_.xi2 = c.value,
                LiveParam::Alpha => c_.alpha = c.value,
                LiveParam::Delta => c_.delta = c.value,
                LiveParam::UMaxV => c_.u_max_v = c.value,
                LiveParam::AmplitudeMm | LiveParam::FrequencyHz | LiveParam::OffsetMm => match &mut cfg.reference {
                    ReferenceConfig::Sine { amplitude_mm, frequency_hz, offset_mm, .. } => match c.param {
                        LiveParam::AmplitudeMm => *amplitude_mm = c.value,
                        LiveParam::FrequencyHz => *frequency_hz = c.value,
                        _ => *offset_mm = c.value,
                    },
                    _ => v.push(
                        c.param.key(),
                        &c.value.to_string(),
                        "is live only for a sine reference (reference.kind = \"sine\")",
                    ),
                },
            }
        }
        cfg.check_into(&mut v);
        if v.errors.is_empty() {
            Ok(cfg)
        } else {
            Err(ConfigError::Invalid(v.errors))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_assignment_names_its_field_value_and_rule() {
        assert_eq!(parse_assignment("controller.k=60").unwrap(), ParamChange { param: LiveParam::K, value: 60.0 });
        let e = parse_assignment("controller.stale_after_periods=3").unwrap_err();
        assert_eq!((e.field.as_str(), e.value.as_str()), ("controller.stale_after_periods", "3"));
        assert!(e.rule.starts_with("is not a live parameter"), "{e}");
        assert_eq!(parse_assignment("controller.k=fast").unwrap_err().rule, "must be a number");
        assert!(parse_assignment("controller.k").is_err());
    }

    #[test]
    fn a_set_is_checked_by_the_configs_rules() {
        let cfg = Config::default();
        let ok = cfg.with_live_changes(&[ParamChange { param: LiveParam::K, value: 60.0 }]).unwrap();
        assert_eq!(ok.controller.k, 60.0);
        let Err(ConfigError::Invalid(errors)) =
            cfg.with_live_changes(&[ParamChange { param: LiveParam::Alpha, value: 1.5 }])
        else {
            panic!("alpha = 1.5 must be refused");
        };
        assert_eq!(errors[0].to_string(), "controller.alpha = 1.5: must satisfy 0 < alpha < 1");
        let mut steps = cfg.clone();
        steps.reference = ReferenceConfig::Steps { steps: vec![[0.0, 10.0]] };
        assert!(steps.with_live_changes(&[ParamChange { param: LiveParam::OffsetMm, value: 1.0 }]).is_err());
    }
}
