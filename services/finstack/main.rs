//! `finstack`: the one command a lab user runs — check a config, simulate, run the stack.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use finstack::{Config, ConfigError};

#[derive(Parser)]
#[command(name = "finstack", version, about = "ESO + NLEF control stack for a pneumatic soft bionic fin")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Validate a config: prints `ok`, or every broken rule (exit 2).
    Check {
        /// Config file (TOML); the embedded config/default.toml when omitted.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Run the real-time stack (controller, valve driver, plant emulator, logger) as separate
    /// processes and write a run directory with latency histograms.
    Run {
        /// Config file (TOML); the embedded config/default.toml when omitted.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run directory (default: runs/<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override `[ipc] prefix`.
        #[arg(long)]
        ipc_prefix: Option<String>,
        /// Do not show progress.
        #[arg(long)]
        quiet: bool,
    },
    /// Simulate the closed loop in-process and write a run directory.
    Sim {
        /// Config file (TOML); the embedded config/default.toml when omitted.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run directory (default: runs/<name>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn load(path: &Option<PathBuf>) -> Result<Config, ExitCode> {
    Config::load(path.as_deref()).map_err(|e| {
        match &e {
            ConfigError::Invalid(errors) => {
                eprintln!("error: invalid config ({} problems):", errors.len());
                errors.iter().for_each(|fe| eprintln!("  {fe}"));
            }
            other => eprintln!("error: {other}"),
        }
        ExitCode::from(2)
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Check { config } => load(&config).map(|_| println!("ok")),
        Command::Sim { config, out } => load(&config).and_then(|cfg| {
            let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&cfg.name));
            let summary = finstack::sim::run_sim_to_dir(&cfg, &out, |_, _| {}).map_err(|e| {
                eprintln!("error: writing {}: {e}", out.display());
                ExitCode::FAILURE
            })?;
            print!("{}", summary.tracking_text());
            println!("wrote {}", out.display());
            Ok(())
        }),
        Command::Run { config, out, ipc_prefix, quiet } => load(&config).and_then(|mut cfg| {
            if let Some(p) = ipc_prefix {
                cfg.ipc.prefix = p;
                cfg.validate().map_err(|e| {
                    eprintln!("error: {e}");
                    ExitCode::from(2)
                })?;
            }
            finstack::rt::install_termination_handler();
            let exe = std::env::current_exe().unwrap_or_default();
            let opts = finstack::launcher::RunOptions {
                out: out.unwrap_or_else(|| PathBuf::from("runs").join(&cfg.name)),
                bin_dir: exe.parent().map(PathBuf::from).unwrap_or_default(),
                progress: !quiet,
            };
            let summary = finstack::launcher::run_stack(&cfg, &opts).map_err(|e| {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            })?;
            print!("{}", finstack::launcher::summary_table(&summary));
            println!("wrote {}", opts.out.display());
            Ok(())
        }),
    };
    result.err().unwrap_or(ExitCode::SUCCESS)
}
