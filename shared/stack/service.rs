//! The stack's processes as roles of one executable: `finstack service <role>` (hidden
//! from the top-level help) is what `finstack run` starts, and the `fin-*` binaries are thin
//! wrappers that run the same code for a hand-started lab set-up. One build, one version:
//! the launcher never picks up a stale binary from an older build.
//!
//! Each role names its process (`prctl(PR_SET_NAME)`), so `ps`, `top` and the iceoryx2 CLI's
//! node list show `fin-controller`, `fin-valve`, `fin-plant`, `fin-logger` and `fin-hw`.

use std::process::ExitCode;
use std::time::Duration;

use crate::claim::FinClaim;
use crate::controller::ControllerLoop;
use crate::hardware::HardwareDriver;
use crate::logger::Recorder;
use crate::origin;
use crate::plant::PlantEmulator;
use crate::process::{self, ProcessArgs, Role, Started};
use crate::sentinel::Sentinel;
use crate::valve_driver::ValveDrivers;
use finstack_data::run_state::{FollowedSources, LiveValues, RunEpoch, RUN_CLOCK_FILE};
use finstack_rt::{self as rt, alloc as rt_alloc, latency};
use finstack_wire::ipc::Ipc;

/// How long a controller waits for the first state sample.
pub const FIRST_STATE_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a restarted controller waits for the states of the sources it follows before its
/// first cycle (the run's clock goes on meanwhile); a fin still without one holds.
pub const RESUME_STATE_WAIT: Duration = Duration::from_secs(1);

/// Sets the calling thread's name (the process name `ps` shows for the main thread); at most
/// 15 bytes are kept.
pub fn set_process_name(name: &str) {
    let mut buf = [0u8; 16];
    let n = name.len().min(15);
    buf[..n].copy_from_slice(&name.as_bytes()[..n]);
    // buf[15] is always NUL, so the name ends at the first NUL (as prctl would read it).
    if let Ok(c) = std::ffi::CStr::from_bytes_until_nul(&buf) {
        let _ = rustix::thread::set_name(c);
    }
}

/// What a role takes from the command line beside [`ProcessArgs`].
#[derive(Debug, Clone, Copy, Default)]
pub struct RoleArgs {
    /// Plant only: override `[plant] source_id`.
    pub source_id: Option<u32>,
    /// Sentinel only: the core to watch.
    pub core: Option<usize>,
}

/// Runs `role` with `args` (and the role's own `extra`) as this process, returning its exit
/// code.
pub fn run(role: Role, args: &ProcessArgs, extra: RoleArgs) -> ExitCode {
    let name = role.process_name();
    set_process_name(name);
    let result = match role {
        Role::Controller => controller(args),
        Role::Valve => valve(args),
        Role::Plant => plant(args, extra.source_id),
        Role::Logger => logger(args),
        Role::Sentinel => sentinel(args, extra.core),
        Role::Hardware => hardware(args),
        Role::Bridge => bridge(args, &crate::bridge::BridgeArgs::default()),
        Role::Foxglove => foxglove(args, &crate::foxglove::FoxgloveArgs::default()),
        Role::Tracer => tracer(args),
    };
    result.err().unwrap_or(ExitCode::SUCCESS)
}

fn controller(args: &ProcessArgs) -> Result<(), ExitCode> {
    const NAME: &str = "fin-controller";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Controller)?;
    // One stack per fin: a launched controller holds its stack's claims (inherited), a
    // hand-started one takes them; either way a fin owned by another stack is refused here.
    let fins = cfg.fin_ids();
    let _claims = FinClaim::for_process_fins(&cfg.ipc.prefix, &fins, NAME).map_err(|e| fail(&e))?;
    // One controller per fin: refuse to start beside a live one of any of these fins.
    let owners = finstack_wire::ipc::live_nodes_where(&cfg.ipc.prefix, |name| {
        fins.iter().any(|&fin| origin::serves_fin(name, origin::CONTROLLER, fin))
    })
    .map_err(|e| fail(&e))?;
    if let Some((name, pid)) = owners.first() {
        let fin = fins.iter().find(|&&f| origin::serves_fin(name, origin::CONTROLLER, f)).expect("it matched");
        return Err(fail(&format!("fin {fin} is already controlled by {name} (pid {pid}); stop it first")));
    }
    let node_name = origin::node_name(origin::CONTROLLER, &fins);
    let ipc = Ipc::open(&cfg.ipc.prefix, &node_name, cfg.fin.id).map_err(|e| fail(&e))?;
    rt::install_stall_injection();
    let mut control = ControllerLoop::open(&cfg, &ipc).map_err(|e| fail(&e))?;
    control.set_initial_source(args.follow);
    // A restarted controller resumes the run an earlier instance began in this run directory,
    // following what that instance followed.
    let resumed = RunEpoch::resume(&args.out, &cfg);
    if resumed.is_some() {
        if let Some(persisted) = FollowedSources::load(&args.out) {
            control.resume_following(&persisted);
        }
        if let Some(live) = LiveValues::load(&args.out) {
            for (fin, values) in &live.fins {
                let list: Vec<String> = values.iter().map(|(p, v)| format!("{p} = {v}")).collect();
                eprintln!("{NAME}: fin {fin} takes over its predecessor's live parameters: {}", list.join(", "));
            }
            control.resume_live(&live);
        }
    }
    process::announce_ready(NAME);
    let wait = if resumed.is_some() { RESUME_STATE_WAIT } else { FIRST_STATE_TIMEOUT };
    let silent = control.wait_for_first_states(wait).map_err(|e| fail(&e))?;
    // Before the run's clock is set: a new run's t_0 is one period from now, and a first
    // release already past would be taken for a resumed run.
    control.identify_peers();
    let followed = control.share_run_state();
    let recorder = followed
        .record_in(&args.out, cfg.rt.io_core)
        .map_err(|e| fail(&format!("starting the follow recorder: {e}")))?;
    let epoch = match resumed {
        Some(e) => {
            eprintln!(
                "{NAME}: resuming the run that began {:.3} s ago ({RUN_CLOCK_FILE} in {}; delete it to start afresh)",
                rt::now_ns().saturating_sub(e.t0_ns) as f64 / 1e9,
                args.out.display()
            );
            for r in control.resumed_following() {
                match (r.following, r.delivering) {
                    (Some(id), true) => eprintln!("{NAME}: fin {} follows source {id}, as before the restart", r.fin),
                    (Some(id), false) => eprintln!(
                        "{NAME}: fin {} follows source {id}, as before the restart, but source {id} has not delivered a state: holding (u = 0) until it does or `finstack swap` picks another",
                        r.fin
                    ),
                    (None, _) => {}
                }
            }
            if !silent.is_empty() {
                eprintln!("{NAME}: no state yet for fin(s) {silent:?}: holding (u = 0) until one arrives");
            }
            e
        }
        None => {
            if !silent.is_empty() {
                let which = args.follow.map_or("a plant or driver".to_string(), |id| format!("source {id}"));
                return Err(fail(&format!("no state sample from {which} within 10 s for fin(s) {silent:?}")));
            }
            // A new run: whatever an earlier run left in this directory is not this run's.
            FollowedSources::finish(&args.out);
            LiveValues::finish(&args.out);
            // On a multiple of the period: the sentinels' releases fall between
            // ([`crate::sentinel::first_release_ns`]).
            let period = cfg.loop_.period_ns();
            let t0 = (rt::now_ns() / period + 2) * period;
            RunEpoch::begin(&args.out, &cfg, t0).unwrap_or_else(|e| {
                eprintln!(
                    "{NAME}: WARNING: writing {RUN_CLOCK_FILE} in {}: {e} — a restarted controller could not resume this run",
                    args.out.display()
                );
                RunEpoch { t0_ns: t0, period_ns: cfg.loop_.period_ns(), last_k: cfg.loop_.last_k() }
            })
        }
    };
    control.start_in(&epoch);
    rt_alloc::enter_rt();
    let result = control.run();
    rt_alloc::leave_rt();
    followed.stop_recording(recorder);
    if control.is_done() {
        RunEpoch::finish(&args.out);
        FollowedSources::finish(&args.out);
        LiveValues::finish(&args.out);
    }
    let report = control.report(rt_report, rt_alloc::stats());
    // The report first: on a full disk it still reaches the launcher (printed on stdout).
    let written = process::write_report(&args.out, "controller.json", &report)
        .and(latency::write_hgrm_files(&args.out, &control.named_histograms()));
    finish(NAME, args, written, result)
}

/// The end of a process: its results must have been written, then the loop's own outcome
/// decides the exit code.
fn finish(
    name: &str,
    args: &ProcessArgs,
    written: std::io::Result<()>,
    result: Result<(), finstack_wire::ipc::IpcError>,
) -> Result<(), ExitCode> {
    written.map_err(|e| process::fail(name, format!("writing results to {}: {e}", args.out.display())))?;
    result.map_err(|e| process::fail(name, e))
}

fn valve(args: &ProcessArgs) -> Result<(), ExitCode> {
    const NAME: &str = "fin-valve";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Valve)?;
    let node = origin::node_name(origin::VALVE_DRIVER, &cfg.fin_ids());
    let ipc = Ipc::open(&cfg.ipc.prefix, &node, cfg.fin.id).map_err(|e| fail(&e))?;
    let mut driver = ValveDrivers::new(&cfg, &ipc).map_err(|e| fail(&e))?;
    process::announce_ready(NAME);
    let result = driver.run();
    let written = process::write_report(&args.out, "valve.json", &driver.report(rt_report))
        .and(latency::write_hgrm_files(&args.out, &[("actuation", driver.actuation().clone())]));
    finish(NAME, args, written, result)
}

fn plant(args: &ProcessArgs, source_id: Option<u32>) -> Result<(), ExitCode> {
    const NAME: &str = "fin-plant";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { mut cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Plant)?;
    cfg.plant.source_id = source_id.unwrap_or(cfg.plant.source_id);
    let node = origin::node_name(origin::PLANT, &[cfg.fin.id]);
    let ipc = Ipc::open(&cfg.ipc.prefix, &node, cfg.fin.id).map_err(|e| fail(&e))?;
    let mut plant = PlantEmulator::new(&cfg, &ipc).map_err(|e| fail(&e))?;
    plant.publish_initial();
    process::announce_ready(NAME);
    let result = plant.run();
    let name = format!("plant-{}.json", cfg.plant.source_id);
    finish(NAME, args, process::write_report(&args.out, &name, &plant.report(rt_report)), result)
}

fn sentinel(args: &ProcessArgs, core: Option<usize>) -> Result<(), ExitCode> {
    const NAME: &str = "fin-sentinel";
    let Some(core) = core else {
        eprintln!("{NAME}: --core is required: the core to watch");
        return Err(ExitCode::from(2));
    };
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } =
        process::start_with(NAME, args, |cfg| crate::sentinel::rt_request(cfg, core))?;
    let ipc = Ipc::open(&cfg.ipc.prefix, &crate::sentinel::node_name(core), cfg.fin.id).map_err(|e| fail(&e))?;
    let mut sentinel = Sentinel::new(&cfg, &ipc, core);
    process::announce_ready(NAME);
    sentinel.run();
    let report = sentinel.report(rt_report);
    let hist_name = format!("sentinel-{core}");
    let written = process::write_report(&args.out, &crate::sentinel::report_file(core), &report)
        .and(latency::write_hgrm_files(&args.out, &[(hist_name.as_str(), sentinel.wake().clone())]));
    finish(NAME, args, written, Ok(()))
}

/// `fin-tracer`: without root or tracefs it says why, in `tracer.json` and on stderr, and
/// waits for the stop like a tracer would (the stack runs on without a trace).
fn tracer(args: &ProcessArgs) -> Result<(), ExitCode> {
    const NAME: &str = "fin-tracer";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: _rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Tracer)?;
    let ipc = Ipc::open(&cfg.ipc.prefix, NAME, cfg.fin.id).map_err(|e| fail(&e))?;
    let report = match crate::tracer::Tracer::start(&cfg, &ipc, &args.out) {
        Ok(mut tracer) => {
            process::announce_ready(NAME);
            tracer.run();
            tracer.report()
        }
        Err(e) => {
            eprintln!("{NAME}: WARNING: no kernel trace: {e}; misses are attributed without it");
            process::announce_ready(NAME);
            while !rt::termination_requested() {
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            crate::tracer::unavailable(&cfg, &e)
        }
    };
    let written = process::write_report(&args.out, crate::tracer::REPORT_FILE, &report);
    finish(NAME, args, written, Ok(()))
}

fn logger(args: &ProcessArgs) -> Result<(), ExitCode> {
    const NAME: &str = "fin-logger";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Logger)?;
    let ipc = Ipc::open(&cfg.ipc.prefix, NAME, cfg.fin.id).map_err(|e| fail(&e))?;
    let recorder = Recorder::new(&ipc, &args.out, Some(rt_report), &cfg).map_err(|e| fail(&e))?;
    process::announce_ready(NAME);
    recorder.run().map(|_| ()).map_err(|e| fail(&e))
}

fn hardware(args: &ProcessArgs) -> Result<(), ExitCode> {
    const NAME: &str = "fin-hw";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Hardware)?;
    if let Err(e) = cfg.hardware.check_fits_loop(&cfg.loop_) {
        eprintln!("{NAME}: invalid config: {e}");
        return Err(ExitCode::from(2));
    }
    // The device of `--fin` (or of the config's first fin), among all the config's fins: the
    // map is the whole stack's, `--fin` only picks the device.
    let whole = ProcessArgs { fin: None, follow: None, ..args.clone() };
    let full = whole.load_or_exit(NAME)?;
    let Some(map) = full.hardware.device_of(&full.fin_ids(), cfg.fin.id) else {
        eprintln!("{NAME}: invalid config: fin {} is not one of the config's fins", cfg.fin.id);
        return Err(ExitCode::from(2));
    };
    crate::hardware::install_unplug_handlers();
    let mut device = crate::device::open_map(&cfg, &map);
    if let Err(e) = crate::hardware::bring_up(device.as_mut()) {
        return Err(fail(&format!("the device {} is unreachable: {e}", device.describe())));
    }
    let node = origin::node_name(origin::HARDWARE, &map.fins);
    let ipc = Ipc::open(&cfg.ipc.prefix, &node, map.fins[0]).map_err(|e| fail(&e))?;
    let mut driver = HardwareDriver::new(&cfg, &ipc, device, &map.fins).map_err(|e| fail(&e))?;
    process::announce_ready(NAME);
    rt_alloc::enter_rt();
    let result = driver.run();
    rt_alloc::leave_rt();
    let zeroed = driver.finish();
    let report = driver.report(rt_report, zeroed, rt_alloc::stats());
    let written = process::write_report(&args.out, "hardware.json", &report)
        .and(latency::write_hgrm_files(&args.out, &driver.histograms()));
    finish(NAME, args, written, result)
}

/// Runs `finstack service bridge` / `fin-bridge` with its own options, returning its exit code.
pub fn run_bridge(args: &ProcessArgs, bridge_args: &crate::bridge::BridgeArgs) -> ExitCode {
    set_process_name(Role::Bridge.process_name());
    bridge(args, bridge_args).err().unwrap_or(ExitCode::SUCCESS)
}

fn bridge(args: &ProcessArgs, bridge_args: &crate::bridge::BridgeArgs) -> Result<(), ExitCode> {
    const NAME: &str = "fin-bridge";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    if bridge_args.listen.is_none() {
        eprintln!("{NAME}: --listen is required: the Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447");
        return Err(ExitCode::from(2));
    }
    if let Err(e) = bridge_args.keys() {
        eprintln!("{NAME}: {e}");
        return Err(ExitCode::from(2));
    }
    // Pinned before Zenoh starts its threads: they inherit the io core.
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Bridge)?;
    let bridge = crate::bridge::Bridge::new(&cfg, bridge_args).map_err(|e| fail(&e))?;
    process::announce_ready(NAME);
    bridge.run(&args.out, Some(rt_report)).map(drop).map_err(|e| fail(&e))
}

/// Runs `finstack service foxglove` / `fin-foxglove` with its own option, returning its exit
/// code.
pub fn run_foxglove(args: &ProcessArgs, fox: &crate::foxglove::FoxgloveArgs) -> ExitCode {
    set_process_name(Role::Foxglove.process_name());
    foxglove(args, fox).err().unwrap_or(ExitCode::SUCCESS)
}

fn foxglove(args: &ProcessArgs, fox: &crate::foxglove::FoxgloveArgs) -> Result<(), ExitCode> {
    const NAME: &str = "fin-foxglove";
    let fail = |e: &dyn std::fmt::Display| process::fail(NAME, e);
    let usage = |e: &dyn std::fmt::Display| {
        eprintln!("{NAME}: {e}");
        ExitCode::from(2)
    };
    let addr = fox.address().map_err(|e| usage(&format!("--ws-listen: {e}")))?;
    // Never on the controller's core: refused before anything is pinned there.
    let cfg = args.load_or_exit(NAME)?;
    if cfg.rt.io_core == cfg.rt.controller_core {
        return Err(usage(&crate::foxglove::FoxgloveError::ControllerCore { core: cfg.rt.io_core }));
    }
    // Pinned before the WebSocket server starts its threads: they inherit the io core.
    let Started { cfg, rt: rt_report, guard: _rt_guard } = process::start(NAME, args, Role::Foxglove)?;
    let ipc = Ipc::open(&cfg.ipc.prefix, NAME, cfg.fin.id).map_err(|e| fail(&e))?;
    let mut feed = crate::foxglove::feed::LocalFeed::new(&cfg, ipc, &addr).map_err(|e| fail(&e))?;
    eprintln!("{NAME}: {} {}", crate::foxglove::SERVING, feed.url());
    // The report first (with the URL): the launcher reads it once the process is ready.
    feed.checkpoint(&args.out, false);
    process::announce_ready(NAME);
    feed.run(&args.out, Some(rt_report)).map(drop).map_err(|e| fail(&e))
}
