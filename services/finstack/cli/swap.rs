//! `finstack swap`: asks a fin's controller to follow another state source
//! (`finstack::ops::swap::swap_source`, or `finstack::ops::remote::swap` through a bridge).

use std::process::ExitCode;

use finstack::ops::swap::SwapOutcome;

use super::{failure, load, ConfigArg};

/// Make a fin's controller follow another state source (hot swap), at a cycle boundary.
/// Refused (exit 1, with the reason) when that source is not delivering valid, fresh
/// states: the controller then keeps following its source.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    /// The fin (default: the config's `[fin] id`).
    #[arg(long)]
    fin: Option<u32>,
    /// The `source_id` of the plant emulator or hardware driver to follow.
    #[arg(long)]
    to: u32,
    /// How long to wait for the controller's answer, ms.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
    /// Swap on a remote stack through its bridge (started with --bridge-allow-control).
    #[command(flatten)]
    remote: finstack::ops::remote::RemoteArgs,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let Args { cfg, fin, to, timeout_ms, remote } = args;
    let mut cfg = load(&cfg)?;
    cfg.fin.id = fin.unwrap_or(cfg.fin.id);
    let timeout = std::time::Duration::from_millis(timeout_ms);
    let outcome = if remote.connect.is_some() {
        finstack::ops::remote::swap(&remote, &cfg, cfg.fin.id, to, timeout).map_err(failure)?
    } else {
        finstack::ops::swap::swap_source(&cfg, to, timeout).map_err(failure)?
    };
    match outcome {
        SwapOutcome::Switched { k } => println!("fin {} now follows source {to} (from cycle k = {k})", cfg.fin.id),
        SwapOutcome::AlreadyFollowing { k } => {
            println!("fin {} already follows source {to} (at cycle k = {k})", cfg.fin.id)
        }
    }
    Ok(())
}
