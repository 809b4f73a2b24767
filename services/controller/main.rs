//! `fin-controller`: the hard-real-time ESO + NLEF loop of one fin.

use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use finstack::controller::{ControllerLoop, ControllerPorts};
use finstack::ipc::Ipc;
use finstack::process::{self, ProcessArgs, Role, Started};
use finstack::rt_alloc::{self, RtAllocator};
use finstack::{latency, rt};

#[global_allocator]
static ALLOC: RtAllocator = RtAllocator;

const NAME: &str = "fin-controller";

/// The real-time control loop: pinned, SCHED_FIFO, mlockall'd; absolute-time releases every
/// period; publishes command and telemetry over iceoryx2.
#[derive(Parser)]
#[command(name = NAME, version)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn run(cli: Cli) -> Result<(), ExitCode> {
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, &cli.args, Role::Controller)?;
    // One controller per fin: refuse to start beside a live one.
    let node_name = finstack::controller::node_name(cfg.fin.id);
    let owners = finstack::ipc::live_nodes_named(&cfg.ipc.prefix, &node_name).map_err(|e| fail(&e))?;
    if let Some(pid) = owners.first() {
        let msg = format!("fin {} is already controlled by {NAME} (pid {pid}); stop it first", cfg.fin.id);
        return Err(fail(&msg));
    }
    let ipc = Ipc::open(&cfg.ipc.prefix, &node_name, cfg.fin.id).map_err(|e| fail(&e))?;
    let mut control = ControllerLoop::new(&cfg, ControllerPorts::open(&ipc).map_err(|e| fail(&e))?);
    process::announce_ready(NAME);
    if !control.wait_for_first_state(Duration::from_secs(10)).map_err(|e| fail(&e))? {
        return Err(fail(&"no state sample from a plant or driver within 10 s"));
    }
    control.start(rt::now_ns() + cfg.loop_.period_ns());
    rt_alloc::enter_rt();
    let result = control.run();
    rt_alloc::leave_rt();
    let report = control.report(rt_report, rt_alloc::stats());
    latency::write_hgrm_files(&cli.args.out, &control.named_histograms())
        .and_then(|()| process::write_report(&cli.args.out, "controller.json", &report))
        .map_err(|e| fail(&format!("writing results to {}: {e}", cli.args.out.display())))?;
    result.map_err(|e| fail(&e))
}

fn main() -> ExitCode {
    run(Cli::parse()).err().unwrap_or(ExitCode::SUCCESS)
}
