//! Why a config could not be used: every broken rule names the field, the value and the rule.

use std::fmt;
use std::path::PathBuf;

/// One broken rule: the field, the value found and the rule it broke.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// Dotted path of the field, e.g. `controller.alpha`.
    pub field: String,
    /// The offending value, as written.
    pub value: String,
    /// The rule, e.g. `must satisfy 0 < alpha < 1`.
    pub rule: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: {}", self.field, self.value, self.rule)
    }
}

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The text is not valid TOML for this schema (syntax, type, or an unknown field).
    #[error("{origin}: {message}")]
    Parse {
        /// File name, or `<string>`.
        origin: String,
        /// The parser's message, naming the field.
        message: String,
    },
    /// The values break one or more rules.
    #[error("{}", join_lines(.0))]
    Invalid(Vec<FieldError>),
}

fn join_lines(errors: &[FieldError]) -> String {
    errors.iter().map(ToString::to_string).collect::<Vec<_>>().join("\n")
}
