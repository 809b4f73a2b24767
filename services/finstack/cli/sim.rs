//! `finstack sim`: the closed loop in one process (`finstack::data::sim_dir::write`), its
//! tracking figures on stdout, and a run directory with the report unless `--no-report`.

use std::path::PathBuf;
use std::process::ExitCode;

use super::{default_out, failure, load_fins, prepare_out_dir, report, ConfigArg};

/// Simulate the closed loop in one process and write a run directory.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
    /// Run directory (default: runs/<name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Number of fins (overrides `[fins] count`): fins `[fin] id` onwards, each on its
    /// travelling-wave phase, written to `fins/<id>/trajectory.csv`.
    #[arg(long)]
    fins: Option<u32>,
    /// Do not write figures and report.html.
    #[arg(long)]
    no_report: bool,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    let cfg = load_fins(&args.cfg, args.fins)?;
    let out = default_out(args.out, &cfg.name);
    prepare_out_dir(&out)?;
    let summary = finstack::data::sim_dir::write(&cfg, &out, |_, _| {})
        .map_err(|e| failure(format!("writing {}: {e}", out.display())))?;
    print!("{}", finstack::view::summary_text::tracking_text(&summary));
    if !args.no_report {
        report::write(&out)?;
    }
    println!("wrote {}", out.display());
    Ok(())
}
