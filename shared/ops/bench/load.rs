//! The load a bench runs under: `stress-ng`, started before the first phase and stopped, with
//! every worker it forked, when the bench ends, however it ends.

use std::process::{Child, Command, Stdio};

use serde::{Deserialize, Serialize};

use crate::child::{self, Signal, Target};
use crate::launcher::STOP_TIMEOUT;

/// Load profiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Load {
    /// No load generator.
    None,
    /// `stress-ng --cpu 2`.
    Cpu,
    /// `stress-ng` with cpu, vm, io, timer and context-switch stressors.
    Mixed,
}

impl std::fmt::Display for Load {
    /// The name as on the command line and in `bench.json`: `none`, `cpu`, `mixed`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Load::None => "none",
            Load::Cpu => "cpu",
            Load::Mixed => "mixed",
        })
    }
}

impl Load {
    /// The stress-ng arguments of this profile (without `--timeout`).
    pub fn stress_args(self) -> &'static [&'static str] {
        match self {
            Load::None => &[],
            Load::Cpu => &["--cpu", "2"],
            Load::Mixed => {
                &["--cpu", "2", "--vm", "1", "--vm-bytes", "256M", "--io", "1", "--timer", "1", "--switch", "1"]
            }
        }
    }
}

/// A running stress-ng, stopped (with its workers) on drop.
pub(super) struct LoadGenerator {
    child: Child,
}

impl LoadGenerator {
    /// Starts `load` for at most `timeout_s` (its own `--timeout`, should the bench be killed
    /// before it can stop it). Returns it, if running, and the command run or why none was, as
    /// `bench.json` records it. A missing stress-ng is said on stderr and is not an error: the
    /// bench still measures, without load.
    pub(super) fn start(load: Load, timeout_s: u64) -> (Option<Self>, String) {
        if load == Load::None {
            return (None, "none".into());
        }
        let Some(bin) = super::which("stress-ng") else {
            let msg = "stress-ng is not installed (apt-get install stress-ng): running WITHOUT load".to_string();
            eprintln!("finstack bench: {msg}");
            return (None, msg);
        };
        let mut cmd = Command::new(&bin);
        cmd.args(load.stress_args()).args(["--timeout", &format!("{timeout_s}s"), "--quiet"]);
        cmd.stdout(Stdio::null()).stderr(Stdio::null()).stdin(Stdio::null());
        let described = format!("{} {} --timeout {timeout_s}s", bin.display(), load.stress_args().join(" "));
        match child::spawn(&mut cmd, Signal::KILL) {
            Ok(child) => (Some(Self { child }), described),
            Err(e) => {
                let msg = format!("stress-ng failed to start ({e}): running WITHOUT load");
                eprintln!("finstack bench: {msg}");
                (None, msg)
            }
        }
    }
}

impl Drop for LoadGenerator {
    fn drop(&mut self) {
        child::stop(&mut self.child, Target::Group, STOP_TIMEOUT);
    }
}
