//! `finstack ipc-hop-receiver` (hidden): the receiving end of `finstack bench`'s IPC hop
//! comparison (`finstack::ops::ipc_bench::receive`).

use std::path::PathBuf;
use std::process::ExitCode;

use finstack::ops::ipc_bench::Transport;

use super::{failure, load, ConfigArg};

/// Receiver side of the IPC hop comparison (started by `finstack bench`).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    #[arg(long, value_enum)]
    transport: Transport,
    #[arg(long)]
    samples: u64,
    #[arg(long)]
    socket: PathBuf,
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let cfg = load(&args.cfg)?;
    finstack::ops::ipc_bench::receive(&cfg, args.transport, args.samples, &args.socket, &args.out).map_err(failure)
}
