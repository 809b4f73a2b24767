//! `fin-foxglove`: the live view in Foxglove for the hand-started lab set-up: the same code as
//! `finstack service foxglove` (which `finstack run --foxglove <addr>` starts).

use std::process::ExitCode;

use clap::Parser;
use finstack::stack::foxglove::FoxgloveArgs;
use finstack::stack::process::ProcessArgs;

/// Serves every topic of every fin of the config (`/fin/<id>/<topic>`, `/fin/<id>/deadline_miss`)
/// and the sentinels' `/host/<core>/stall` on a read-only Foxglove WebSocket server (CDR, the
/// recording's ros2msg schemas), at `--ws-listen` (127.0.0.1:8765 by default); an ordinary
/// iceoryx2 subscriber at SCHED_OTHER on the io core that never holds the stack up.
#[derive(Parser)]
#[command(name = "fin-foxglove", version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
    #[command(flatten)]
    foxglove: FoxgloveArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    finstack::stack::service::run_foxglove(&cli.args, &cli.foxglove)
}
