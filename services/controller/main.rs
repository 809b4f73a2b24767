//! `fin-controller`: the hard-real-time ESO + NLEF loop of one fin.
//! A thin wrapper for the hand-started lab set-up: the same code as `finstack service controller`.

use std::process::ExitCode;

use clap::Parser;
use finstack::stack::process::{ProcessArgs, Role};
use finstack::stack::service::RoleArgs;

#[global_allocator]
static ALLOC: finstack::rt::alloc::RtAllocator = finstack::rt::alloc::RtAllocator;

/// The real-time control loop: pinned, SCHED_FIFO, mlockall'd; absolute-time releases every
/// period; publishes command and telemetry over iceoryx2.
#[derive(Parser)]
#[command(name = "fin-controller", version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    finstack::stack::service::run(Role::Controller, &cli.args, RoleArgs::default())
}
