//! `finstack top`: the live terminal view (`finstack::view::top::run_top`, a telemetry
//! subscriber), or through a bridge `finstack::ops::remote::top`.

use std::process::ExitCode;

use finstack::view::top::{TopError, TopState};

use super::{failure, load, usage_error, ConfigArg};

/// Live terminal view of a running stack (an ordinary telemetry subscriber).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    /// Fins to show, e.g. `--fins 0,1,2` (default: the config's fins, `[fin] id` onwards,
    /// `[fins] count` of them). Several fins are shown as a row each (mode, r, response
    /// p99, misses, a sparkline of r) beside a fin × time heat map of z.
    #[arg(long, value_delimiter = ',')]
    fins: Vec<u32>,
    /// Screen refresh interval, ms.
    #[arg(long, default_value_t = 250)]
    refresh_ms: u64,
    /// Show a remote stack through its bridge (`finstack run --bridge …` there).
    #[command(flatten)]
    remote: finstack::ops::remote::RemoteArgs,
    /// With --connect: no terminal; collect for this many seconds, then print one frame.
    #[arg(long, value_name = "SECONDS", requires = "connect")]
    snapshot_after: Option<f64>,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let Args { cfg, fins, refresh_ms, remote, snapshot_after } = args;
    let cfg = load(&cfg)?;
    let fins = if fins.is_empty() { cfg.fin_ids() } else { fins };
    let refresh = std::time::Duration::from_millis(refresh_ms);
    let (core, deadline) = (cfg.rt.controller_core, cfg.loop_.deadline_ns());
    let shown = if remote.connect.is_some() {
        let snapshot = match snapshot_after {
            Some(s) if !(s.is_finite() && s > 0.0 && s <= 3600.0) => {
                return Err(usage_error(&format!("--snapshot-after = {s}: must satisfy 0 < s <= 3600")))
            }
            Some(s) => Some((std::time::Duration::from_secs_f64(s), 120, 14)),
            None => None,
        };
        TopState::new(&fins).and_then(|state| {
            let state = state.with_timing(core, deadline);
            finstack::ops::remote::top(&remote, state, refresh, snapshot)
        })
    } else {
        finstack::view::top::run_top(&cfg.ipc.prefix, &fins, refresh, core, deadline)
    };
    shown.map_err(|e| match e {
        TopError::NoFins | TopError::DuplicateFin(_) | TopError::InvalidRefresh(_) => usage_error(&e.to_string()),
        other => failure(other),
    })
}
