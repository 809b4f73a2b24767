//! `fin-valve`: applies each command to the two proportional-valve channels, with a watchdog.

use std::process::ExitCode;

use clap::Parser;
use finstack::ipc::Ipc;
use finstack::latency;
use finstack::process::{self, ProcessArgs, Role, Started};
use finstack::valve_driver::ValveDriver;

const NAME: &str = "fin-valve";

/// The valve driver: wakes on each command, maps u to the lower/upper channels, clamps,
/// publishes what it applied; vents both channels when commands stop or on shutdown.
#[derive(Parser)]
#[command(name = NAME, version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn run(cli: Cli) -> Result<(), ExitCode> {
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, &cli.args, Role::Valve)?;
    let ipc = Ipc::open(&cfg.ipc.prefix, NAME, cfg.fin.id).map_err(|e| fail(&e))?;
    let mut driver = ValveDriver::new(&cfg, &ipc).map_err(|e| fail(&e))?;
    process::announce_ready(NAME);
    let result = driver.run();
    latency::write_hgrm_files(&cli.args.out, &[("actuation", driver.actuation().clone())])
        .and_then(|()| process::write_report(&cli.args.out, "valve.json", &driver.report(rt_report)))
        .map_err(|e| fail(&format!("writing results to {}: {e}", cli.args.out.display())))?;
    result.map_err(|e| fail(&e))
}

fn main() -> ExitCode {
    run(Cli::parse()).err().unwrap_or(ExitCode::SUCCESS)
}
