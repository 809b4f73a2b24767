//! `finstack report`: figures and report.html for a run directory
//! (`finstack::view::report::write_report`); [`write`] is also what `sim` and `run` call.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::failure;

/// Figures (SVG + PNG) and a self-contained report.html for a run directory (sim, run or
/// bench).
#[derive(clap::Args)]
pub struct Args {
    /// The run directory.
    dir: PathBuf,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    write(&args.dir)
}

/// Writes the report of `dir` and names it on stdout.
pub fn write(dir: &Path) -> Result<(), ExitCode> {
    let files = finstack::view::report::write_report(dir).map_err(failure)?;
    println!("report: {} ({} figures)", files.html.display(), files.figures.len());
    Ok(())
}
