//! `fin-plant`: the fin model as a process, in lockstep with the controller or free-running.

use std::process::ExitCode;

use clap::Parser;
use finstack::ipc::Ipc;
use finstack::plant_emulator::PlantEmulator;
use finstack::process::{self, ProcessArgs, Role, Started};

const NAME: &str = "fin-plant";

/// The plant emulator: the paper's fin model driven by the applied valve voltages; publishes
/// the measured position. Swap it for a hardware driver that speaks the same topics.
#[derive(Parser)]
#[command(name = NAME, version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
    /// Override `[plant] source_id` (run a second emulator beside the first).
    #[arg(long)]
    source_id: Option<u32>,
}

fn run(cli: Cli) -> Result<(), ExitCode> {
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { mut cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, &cli.args, Role::Plant)?;
    cfg.plant.source_id = cli.source_id.unwrap_or(cfg.plant.source_id);
    let ipc = Ipc::open(&cfg.ipc.prefix, NAME, cfg.fin.id).map_err(|e| fail(&e))?;
    let mut plant = PlantEmulator::new(&cfg, &ipc).map_err(|e| fail(&e))?;
    plant.publish_initial();
    process::announce_ready(NAME);
    let result = plant.run();
    let name = format!("plant-{}.json", cfg.plant.source_id);
    process::write_report(&cli.args.out, &name, &plant.report(rt_report))
        .map_err(|e| fail(&format!("writing results to {}: {e}", cli.args.out.display())))?;
    result.map_err(|e| fail(&e))
}

fn main() -> ExitCode {
    run(Cli::parse()).err().unwrap_or(ExitCode::SUCCESS)
}
