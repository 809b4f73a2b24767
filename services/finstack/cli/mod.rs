//! The `finstack` command line: the parser, the table of commands, the helpers they share,
//! and [`main`], which dispatches to one module per command (`services/finstack/main.rs`
//! only calls [`main`]). Each command module holds its `Args` (the flags and their help
//! text) and a `run` that calls the layer crates.
//!
//! Adding a command: a file `cli/<name>.rs` with `Args` and `run`, a `mod` line, a variant
//! in [`Cmd`] and an arm in [`main`].

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use finstack::config::{Config, ConfigError};

mod bench;
mod check;
mod export;
mod fit;
mod foxglove;
mod ipc_hop_receiver;
mod ipc_pong;
mod record;
mod replay;
mod report;
mod run;
mod service;
mod set;
mod sim;
mod swap;
mod top;
mod tune;

#[derive(Parser)]
#[command(name = "finstack", version, about = "ESO + NLEF real-time control stack for a pneumatic soft bionic fin")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

// The commands, in the order `finstack --help` lists them; each one's help text is its
// `Args`' doc comment. (Not a doc comment: clap would take it as `finstack`'s own about.)
#[derive(Subcommand)]
enum Cmd {
    Check(check::Args),
    Sim(sim::Args),
    Run(run::Args),
    Swap(swap::Args),
    Set(set::Args),
    Replay(replay::Args),
    Fit(fit::Args),
    Tune(tune::Args),
    Report(report::Args),
    Top(top::Args),
    Record(record::Args),
    Foxglove(foxglove::Args),
    Export(export::Args),
    Bench(bench::Args),
    #[command(hide = true)]
    Service(service::Args),
    #[command(hide = true)]
    IpcHopReceiver(ipc_hop_receiver::Args),
    #[command(hide = true)]
    IpcPong(ipc_pong::Args),
}

/// Parses the command line and runs the command.
pub fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Cmd::Check(args) => check::run(args),
        Cmd::Sim(args) => sim::run(args),
        Cmd::Run(args) => run::run(args),
        Cmd::Swap(args) => swap::run(args),
        Cmd::Set(args) => set::run(args),
        Cmd::Replay(args) => replay::run(args),
        Cmd::Fit(args) => fit::run(args),
        Cmd::Tune(args) => tune::run(args),
        Cmd::Report(args) => report::run(args),
        Cmd::Top(args) => top::run(args),
        Cmd::Record(args) => record::run(args),
        Cmd::Foxglove(args) => foxglove::run(args),
        Cmd::Export(args) => export::run(args),
        Cmd::Bench(args) => bench::run(args),
        // A stack process exits with the code its role gives.
        Cmd::Service(args) => return service::run(args),
        Cmd::IpcHopReceiver(args) => ipc_hop_receiver::run(args),
        Cmd::IpcPong(args) => ipc_pong::run(args),
    };
    result.err().unwrap_or(ExitCode::SUCCESS)
}

#[derive(clap::Args, Clone)]
struct ConfigArg {
    /// Config file (TOML); the embedded config/default.toml when omitted.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override `[ipc] prefix` (isolates this stack from others on the machine).
    #[arg(long)]
    ipc_prefix: Option<String>,
}

impl ConfigArg {
    fn load(&self) -> Result<Config, ConfigError> {
        Config::load_with(self.config.as_deref(), |cfg| {
            if let Some(p) = &self.ipc_prefix {
                cfg.ipc.prefix = p.clone();
            }
        })
    }
}

fn load(arg: &ConfigArg) -> Result<Config, ExitCode> {
    arg.load().map_err(report_config_error)
}

/// [`load`] with `--fins N` applied before validation (a bad N is a config error naming
/// `fins.count`).
fn load_fins(arg: &ConfigArg, fins: Option<u32>) -> Result<Config, ExitCode> {
    Config::load_with(arg.config.as_deref(), |cfg| {
        if let Some(p) = &arg.ipc_prefix {
            cfg.ipc.prefix = p.clone();
        }
        if let Some(n) = fins {
            cfg.fins.count = n;
        }
    })
    .map_err(report_config_error)
}

/// Creates the run directory and checks that it takes a file, before anything starts: a bad
/// `--out` is a usage error (exit 2), not a failure halfway through a run.
fn prepare_out_dir(out: &Path) -> Result<(), ExitCode> {
    let probe = out.join(".finstack-write-test");
    let result = std::fs::create_dir_all(out)
        .and_then(|()| std::fs::write(&probe, b""))
        .and_then(|()| std::fs::remove_file(&probe));
    result.map_err(|e| usage_error(&format!("--out {}: cannot write the run directory: {e}", out.display())))
}

/// A bad config: one line naming every broken rule (`finstack check` lists them instead).
fn report_config_error(e: ConfigError) -> ExitCode {
    match &e {
        ConfigError::Invalid(errors) => {
            let all: Vec<String> = errors.iter().map(ToString::to_string).collect();
            eprintln!("error: invalid config: {}", all.join("; "));
        }
        other => eprintln!("error: {other}"),
    }
    ExitCode::from(2)
}

/// `key=value` live-parameter assignments (`set`, `replay --set`); every bad one is named
/// (exit 2).
fn parse_assignments(assignments: &[String]) -> Result<Vec<finstack::model::live::ParamChange>, ExitCode> {
    let (good, bad): (Vec<_>, Vec<_>) =
        assignments.iter().map(|a| finstack::config::parse_assignment(a)).partition(Result::is_ok);
    if bad.is_empty() {
        Ok(good.into_iter().filter_map(Result::ok).collect())
    } else {
        Err(report_config_error(ConfigError::Invalid(bad.into_iter().filter_map(Result::err).collect())))
    }
}

/// A bad argument: the message on stderr, exit 2.
fn usage_error(msg: &str) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::from(2)
}

/// A runtime failure: the error on stderr, exit 1.
fn failure(e: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {e}");
    ExitCode::FAILURE
}

/// `--out`, or `runs/<name>`.
fn default_out(out: Option<PathBuf>, name: &str) -> PathBuf {
    out.unwrap_or_else(|| PathBuf::from("runs").join(name))
}

/// This executable, which `run` and `bench` start again as the stack's processes.
fn exe() -> PathBuf {
    std::env::current_exe().unwrap_or_else(|_| PathBuf::from("finstack"))
}
