//! `fin-logger`: records every sample of every topic of one fin (MCAP + trajectory.csv).

use std::process::ExitCode;

use clap::Parser;
use finstack::ipc::Ipc;
use finstack::process::{self, ProcessArgs, Role, Started};
use finstack::recorder::Recorder;

const NAME: &str = "fin-logger";

/// The logger: subscribes to state, command, valve and telemetry; writes recording.mcap,
/// trajectory.csv and logger.json (a restarted logger: recording.<n>.mcap, …); flushes every
/// 250 ms and on SIGINT/SIGTERM. Never blocks the others.
#[derive(Parser)]
#[command(name = NAME, version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn run(cli: Cli) -> Result<(), ExitCode> {
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, &cli.args, Role::Logger)?;
    let ipc = Ipc::open(&cfg.ipc.prefix, NAME, cfg.fin.id).map_err(|e| fail(&e))?;
    let recorder = Recorder::new(&ipc, &cli.args.out, Some(rt_report)).map_err(|e| fail(&e))?;
    process::announce_ready(NAME);
    recorder.run().map(|_| ()).map_err(|e| fail(&e))
}

fn main() -> ExitCode {
    run(Cli::parse()).err().unwrap_or(ExitCode::SUCCESS)
}
