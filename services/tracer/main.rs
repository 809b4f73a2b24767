//! `fin-tracer`: the kernel's record of each deadline miss, for the hand-started lab set-up:
//! the same code as `finstack service tracer` (which `finstack run --trace` starts).

use std::process::ExitCode;

use clap::Parser;
use finstack::stack::process::{ProcessArgs, Role};
use finstack::stack::service::{run, RoleArgs};

/// Streams the stack's cores' scheduler, interrupt and timer events from a tracefs instance of
/// its own (root), keeps the last seconds in memory, and for every deadline miss the
/// controller's telemetry flags writes `misses/k<k>.txt` (a verdict, then the controller
/// core's timeline) and, at exit, `tracer.json`. SCHED_OTHER on the I/O core.
#[derive(Parser)]
#[command(name = "fin-tracer", version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    run(Role::Tracer, &cli.args, RoleArgs::default())
}
