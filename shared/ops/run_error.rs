//! Why a run failed: the one error of the launcher and the merge, which both name a
//! run-directory file they could not read or write the same way ([`output_err`]).

use std::path::{Path, PathBuf};

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Another stack owns the fin (or its claim file is unusable): nothing was started.
    #[error(transparent)]
    Claim(#[from] finstack_stack::claim::ClaimError),
    /// `[rt] require_rt = true` and the machine will refuse part of the real-time set-up:
    /// nothing was started.
    #[error("rt.require_rt = true, but {0}")]
    RtRequired(String),
    /// The config does not fit the chosen state source (exit 2): nothing was started.
    #[error("invalid config for --plant {plant}: {error}")]
    Config {
        /// `hardware` or `both`.
        plant: &'static str,
        /// The field, value and rule.
        error: finstack_config::FieldError,
    },
    /// The device of `[hardware]` does not answer: nothing was started.
    #[error("the device {device} is unreachable: {why}; nothing was started")]
    DeviceUnreachable {
        /// Backend, address, unit.
        device: String,
        /// What failed.
        why: finstack_stack::device::DeviceError,
    },
    /// A binary could not be started.
    #[error("cannot start {process} ({path}): {source}")]
    Spawn {
        /// Process name.
        process: String,
        /// Binary path.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// A process did not become ready.
    #[error("{process} did not become ready: {why}")]
    NotReady {
        /// Process name.
        process: String,
        /// What happened instead.
        why: String,
    },
    /// A process exited while the run was going on.
    #[error("{process} exited unexpectedly ({status}); the stack was stopped and the valves vented")]
    UnexpectedExit {
        /// Process name.
        process: String,
        /// Its exit status.
        status: String,
    },
    /// The results could not be read or written.
    #[error("run directory {path}: {detail}")]
    Output {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
}

/// `RunError::Output` for `path`: the one way the launcher and the merge name a run-directory
/// file they could not read or write.
pub(crate) fn output_err(path: &Path, e: impl std::fmt::Display) -> RunError {
    RunError::Output { path: path.to_path_buf(), detail: e.to_string() }
}
