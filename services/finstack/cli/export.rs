//! `finstack export`: a run directory's recording for other tools; `--csv` is
//! `finstack::view::export::export_csv` (one CSV per topic).

use std::path::PathBuf;
use std::process::ExitCode;

use super::{failure, usage_error};

/// Export a run directory's recording for other tools.
#[derive(clap::Args)]
pub struct Args {
    /// The run directory (holding recording.mcap).
    dir: PathBuf,
    /// One CSV per topic (`<topic>.csv` in the run directory).
    #[arg(long)]
    csv: bool,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    if !args.csv {
        return Err(usage_error("finstack export: choose a format (--csv)"));
    }
    let files = finstack::view::export::export_csv(&args.dir).map_err(failure)?;
    files.iter().for_each(|f| println!("wrote {}", f.display()));
    Ok(())
}
