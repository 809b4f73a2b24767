//! `finstack replay`: `finstack::ops::replay::replay` feeds a run's recording back through
//! the controller's code; this prints one line per fin and fails when an unchanged replay
//! does not reproduce the recorded commands.

use std::path::PathBuf;
use std::process::ExitCode;

use finstack::ops::replay::{FinReplay, ReplayError};

use super::{failure, parse_assignments, report_config_error};

/// Feed a run's recording back through the controller's code (one process, no clock, no
/// IPC) and compare u cycle by cycle with the recorded commands: every difference is 0 on
/// an unchanged run (exit 1 names the first cycle that differs, with its inputs). With
/// `--set` it shows what other parameters would have commanded on the same measurements.
/// Writes `RUN_DIR/replay/`: replay.json, replay.csv, a figure of recorded and replayed u.
#[derive(clap::Args)]
pub struct Args {
    /// A `finstack run` directory.
    run_dir: PathBuf,
    /// `key=value` live parameters to replay with instead of the run's, e.g.
    /// `--set controller.k=60` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Where to write (default: RUN_DIR/replay).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let Args { run_dir, set, out } = args;
    let changes = parse_assignments(&set)?;
    let report = finstack::ops::replay::replay(&run_dir, &changes, out.as_deref()).map_err(|e| match e {
        ReplayError::Config { source, .. } => report_config_error(source),
        other => failure(other),
    })?;
    let out = out.unwrap_or_else(|| run_dir.join("replay"));
    for f in &report.fins {
        print_fin(f, changes.is_empty());
    }
    println!("wrote {}", out.display());
    if changes.is_empty() && !report.exact() {
        return Err(failure("the replay does not reproduce the recorded commands"));
    }
    Ok(())
}

/// One fin's line, and on an unchanged replay the first cycle that differs.
fn print_fin(f: &FinReplay, unchanged: bool) {
    let mut line = format!("fin {}: {} cycles replayed", f.fin, f.cycles);
    if f.controllers > 1 {
        line += &format!(" ({} controller instances)", f.controllers);
    }
    if f.differing == 0 {
        line += ", Δu = 0 on every one";
    } else {
        line += &format!(", {} differ (max |Δu| = {:.6} V)", f.differing, f.max_abs_du_v);
    }
    println!("{line}");
    if let (Some(c), true) = (f.first_difference, unchanged) {
        println!(
            "  first difference at k = {}: z = {} mm, z_d = {} mm, ẑ1 = {}, ẑ2 = {}, flags = {:#x}: recorded u = {} V, replayed u = {} V",
            c.k, c.y_mm, c.z_d_mm, c.z1_hat_mm, c.z2_hat, c.flags, c.u_recorded_v, c.u_replayed_v
        );
    }
}
