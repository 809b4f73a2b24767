//! `finstack ipc-pong` (hidden): the answering end of `finstack bench`'s IPC ping-pong
//! (`finstack::ops::ipc_bench::pong`).

use std::process::ExitCode;

use finstack::ops::ipc_bench::Placement;

use super::{failure, load, ConfigArg};

/// Ponger side of the IPC ping-pong (started by `finstack bench`).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    #[arg(long, value_enum)]
    placement: Placement,
    /// Round trips to answer, warm-up included.
    #[arg(long)]
    round_trips: u64,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let cfg = load(&args.cfg)?;
    finstack::ops::ipc_bench::pong(&cfg, args.placement, args.round_trips).map_err(failure)
}
