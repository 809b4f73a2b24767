//! `finstack check`: loads and validates a config (`finstack::config`), printing `ok` or
//! every broken rule, one per line.

use std::process::ExitCode;

use finstack::config::ConfigError;

use super::{report_config_error, ConfigArg};

/// Validate a config: prints `ok`, or every broken rule (exit 2).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    cfg: ConfigArg,
}

pub fn run(args: Args) -> Result<(), ExitCode> {
    match args.cfg.load() {
        Ok(_) => {
            println!("ok");
            Ok(())
        }
        Err(ConfigError::Invalid(errors)) => {
            eprintln!("invalid config ({} problem{}):", errors.len(), if errors.len() == 1 { "" } else { "s" });
            errors.iter().for_each(|fe| eprintln!("  {fe}"));
            Err(ExitCode::from(2))
        }
        Err(other) => Err(report_config_error(other)),
    }
}
