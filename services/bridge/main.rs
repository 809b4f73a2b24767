//! `fin-bridge`: the stack's topics on Zenoh, for the hand-started lab set-up: the same code
//! as `finstack service bridge` (which `finstack run --bridge <endpoint>` starts).

use std::process::ExitCode;

use clap::Parser;
use finstack::stack::bridge::BridgeArgs;
use finstack::stack::process::ProcessArgs;

/// Republishes every topic of every fin of the config (`fin/<id>/<topic>`) on Zenoh as
/// `<NS>/fin/<id>/<topic>` (JSON, the recording's message), listening on `--listen`; an
/// ordinary iceoryx2 subscriber at SCHED_OTHER on the io core that never holds the stack up.
#[derive(Parser)]
#[command(name = "fin-bridge", version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
    #[command(flatten)]
    bridge: BridgeArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    finstack::stack::service::run_bridge(&cli.args, &cli.bridge)
}
