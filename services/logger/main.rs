//! `fin-logger`: records every sample of every topic of one fin (MCAP + trajectory.csv).
//! A thin wrapper for the hand-started lab set-up: the same code as `finstack service logger`.

use std::process::ExitCode;

use clap::Parser;
use finstack::stack::process::{ProcessArgs, Role};
use finstack::stack::service::RoleArgs;

/// Counts the drains' allocator calls (`logger.json`'s `drain`).
#[global_allocator]
static ALLOC: finstack::rt::alloc::RtAllocator = finstack::rt::alloc::RtAllocator;

/// The logger: subscribes to state, command, valve and telemetry; writes recording.mcap,
/// trajectory.csv and logger.json (a restarted logger: `recording.<n>.mcap`, …); flushes every
/// 250 ms and on SIGINT/SIGTERM. Never blocks the others.
#[derive(Parser)]
#[command(name = "fin-logger", version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    finstack::stack::service::run(Role::Logger, &cli.args, RoleArgs::default())
}
