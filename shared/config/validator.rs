//! The collector of broken rules that every section's checks add to.

use crate::FieldError;

/// Collects broken rules (the hardware section's checks add theirs).
#[derive(Default)]
pub(crate) struct Validator {
    pub(crate) errors: Vec<FieldError>,
}

impl Validator {
    /// Every broken rule, or `Ok`.
    pub(crate) fn into_result(self) -> Result<(), crate::ConfigError> {
        if self.errors.is_empty() {
            Ok(())
        } else {
            Err(crate::ConfigError::Invalid(self.errors))
        }
    }

    pub(crate) fn push(&mut self, field: &str, value: &str, rule: &str) {
        self.errors.push(FieldError { field: field.into(), value: value.into(), rule: rule.into() });
    }

    /// Records an error and returns false when `value` is NaN or infinite.
    pub(crate) fn finite(&mut self, field: &str, value: f64) -> bool {
        if value.is_finite() {
            true
        } else {
            self.push(field, &value.to_string(), "must be a finite number");
            false
        }
    }

    /// Checks value > 0; returns whether it is (so that further rules are checked only then).
    pub(crate) fn positive(&mut self, field: &str, value: f64) -> bool {
        if self.finite(field, value) && value <= 0.0 {
            let short = field.rsplit('.').next().unwrap_or(field);
            self.push(field, &value.to_string(), &format!("must satisfy {short} > 0"));
            return false;
        }
        value.is_finite()
    }

    pub(crate) fn non_negative(&mut self, field: &str, value: f64) {
        if self.finite(field, value) && value < 0.0 {
            let short = field.rsplit('.').next().unwrap_or(field);
            self.push(field, &value.to_string(), &format!("must satisfy {short} >= 0"));
        }
    }
}
