//! `finstack foxglove`: serves a remote stack, read through its bridge, to Foxglove over a
//! WebSocket (`finstack::ops::foxglove_remote::serve`).

use std::process::ExitCode;

use super::{failure, load, usage_error, ConfigArg};

/// Live view of a remote stack in Foxglove, through its bridge: the same read-only
/// WebSocket server as `finstack run --foxglove` (channels `/fin/<id>/<topic>`,
/// `/fin/<id>/deadline_miss`, `/host/<core>/stall`, CDR with the recording's schemas).
/// Prints `finstack foxglove: serving ws://HOST:PORT` on stderr.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    #[command(flatten)]
    remote: finstack::ops::remote::RemoteArgs,
    /// Address of the WebSocket server, `<ip>:<port>` (port 0: the system picks one).
    #[arg(long, value_name = "ADDR", default_value = finstack::stack::foxglove::DEFAULT_ADDR)]
    listen: String,
    /// The fins to show, e.g. `--fin 0 --fin 1` or `--fin 0,1` (default: the config's,
    /// `[fin] id` and `[fins] count`).
    #[arg(long, value_delimiter = ',', value_name = "N")]
    fin: Vec<u32>,
    /// Stop after this many seconds (default: at SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let Args { cfg, remote, listen, fin, duration } = args;
    let cfg = load(&cfg)?;
    if remote.connect.is_none() {
        return Err(usage_error(
            "finstack foxglove: --connect <endpoint> is required (the bridge of the stack to view; \
             for this machine's stack: finstack run --foxglove ADDR)",
        ));
    }
    let listen: finstack::stack::foxglove::LiveAddr =
        listen.parse().map_err(|e| usage_error(&format!("--listen: {e}")))?;
    if let Some(d) = duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        return Err(usage_error(&format!("--duration = {d}: must be > 0 seconds")));
    }
    let fins = if fin.is_empty() { cfg.fin_ids() } else { fin };
    let duration = duration.map(std::time::Duration::from_secs_f64);
    let report = finstack::ops::foxglove_remote::serve(&remote, &fins, &listen, duration).map_err(failure)?;
    println!(
        "served {} messages to {} client(s) ({} undecodable) from {}",
        report.served, report.clients_seen, report.undecodable, report.source
    );
    Ok(())
}
