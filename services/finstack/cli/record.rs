//! `finstack record`: records a remote stack through its bridge
//! (`finstack::ops::remote::record`) into a run directory like the stack's own logger's.

use std::path::PathBuf;
use std::process::ExitCode;

use super::{failure, load, prepare_out_dir, usage_error, ConfigArg};

/// Record a remote stack through its bridge: the same recording.mcap and trajectory.csv
/// as the stack's own logger writes (plus remote.json with the counts and latencies).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    #[command(flatten)]
    remote: finstack::ops::remote::RemoteArgs,
    /// The directory to write.
    #[arg(long)]
    out: PathBuf,
    /// The fins to record (default: the config's, `[fin] id` and `[fins] count`).
    #[arg(long, value_delimiter = ',')]
    fins: Vec<u32>,
    /// Stop after this many seconds (default: at SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Stop by itself half a second after every fin's last cycle.
    #[arg(long)]
    until_last: bool,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let Args { cfg, remote, out, fins, duration, until_last } = args;
    let cfg = load(&cfg)?;
    if remote.connect.is_none() {
        return Err(usage_error(
            "finstack record: --connect <endpoint> is required (the bridge of the stack to record)",
        ));
    }
    if let Some(d) = duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        return Err(usage_error(&format!("--duration = {d}: must be > 0 seconds")));
    }
    let fins = if fins.is_empty() { cfg.fin_ids() } else { fins };
    prepare_out_dir(&out)?;
    let report = finstack::ops::remote::record(
        &remote,
        &fins,
        &out,
        duration.map(std::time::Duration::from_secs_f64),
        until_last,
        cfg.recording.encoding,
    )
    .map_err(failure)?;
    let total: u64 = report.recorded.values().sum();
    println!("recorded {total} messages from {} into {}", report.endpoint, out.display());
    Ok(())
}
