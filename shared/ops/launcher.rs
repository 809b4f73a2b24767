// Long file: the launcher is one supervision story (spawn and readiness, the fault plan, exits, the stop order, the run) that reads best in one place.
//! `finstack run`: starts the processes of one fin from one config, with a stall sentinel on
//! each core they use, supervises them and stops them; [`crate::merge`] then turns what
//! they measured into `summary.json` (DESIGN.md §2, §6).
//!
//! Start order is the sentinels, logger, plant (emulator and/or hardware driver, `--plant`),
//! valve driver, controller; each must print its `READY` line before the next starts, so
//! every port exists before the first release. An unexpected exit stops the rest (controller
//! first, so the valves vent) and fails the run. SIGINT/SIGTERM stops everything in order —
//! controller, valve driver (vents), plant, logger (flushes), sentinels last — and still
//! writes the summary. The bridge (`--bridge`) and the live view (`--foxglove`) start after
//! the sentinels; their exits are reported, never fatal.

use std::io::{BufRead, BufReader};
use std::os::fd::RawFd;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::child::{self, Signal, Stopped, Target};
use crate::faults::{Fault, FaultAction, FaultEvent};
use crate::progress::Progress;
use crate::run_dir::{remove_previous_results, PrintedReports};
use crate::run_error::output_err;
pub use crate::run_error::RunError;
use finstack_config::Config;
use finstack_data::summary::RunSummary;
use finstack_rt::termination_requested;
use finstack_stack::claim::FinClaim;
use finstack_stack::process::{Role, READY_PREFIX};

/// How long a process may take to print `READY`.
pub const READY_TIMEOUT: Duration = Duration::from_secs(15);
/// How long a process may take to exit after SIGTERM before it is killed.
pub const STOP_TIMEOUT: Duration = Duration::from_secs(5);

/// What provides the fin's state: `finstack run --plant`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum PlantSource {
    /// The plant emulator `fin-plant` alone.
    #[default]
    Emulator,
    /// The hardware driver `fin-hw` alone, on the device of `[hardware]`.
    Hardware,
    /// Both: the controller follows the emulator until `finstack swap --to <hardware.source_id>`.
    Both,
}

impl PlantSource {
    /// Whether the hardware driver runs.
    pub fn has_hardware(self) -> bool {
        self != PlantSource::Emulator
    }

    /// Whether the plant emulator runs.
    pub fn has_emulator(self) -> bool {
        self != PlantSource::Hardware
    }
}

/// Where and how to run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// The run directory.
    pub out: PathBuf,
    /// The `finstack` executable whose `service <role>` modes are the stack's processes
    /// (normally the running one: `std::env::current_exe()`).
    pub exe: PathBuf,
    /// Show progress while running.
    pub progress: bool,
    /// Faults to inject (kills and restarts at given times).
    pub faults: Vec<Fault>,
    /// Keep running when a process other than the controller exits (it is reported, not
    /// fatal). Without it, any unexpected exit stops the stack and fails the run.
    pub keep_going: bool,
    /// What provides the fin's state.
    pub plant: PlantSource,
    /// Several fins: one process set per fin (controller, valve driver, plant emulator and
    /// logger each `--fin <id>`, results in `fins/<id>/`) instead of one controller, valve
    /// driver and logger for all — the lab's hand-started layout, and the bench's reference.
    pub per_fin_processes: bool,
    /// `--bridge …`: start `fin-bridge` with these options (it is not needed by the loop: its
    /// exit is reported, never fatal).
    pub bridge: Option<finstack_stack::bridge::BridgeArgs>,
    /// `--foxglove ADDR`: start `fin-foxglove` serving the live view there (not needed by the
    /// loop: its exit is reported, never fatal).
    pub foxglove: Option<finstack_stack::foxglove::LiveAddr>,
    /// Leave the launcher (and what it starts without a core of its own: the tracer, the
    /// tools) on every core instead of pinning it to the I/O core: only for the A/B pair
    /// `finstack bench --compare pinning`.
    pub launcher_unpinned: bool,
}

struct Proc {
    name: &'static str,
    /// The fin of a per-fin process (each fin's plant emulator in a several-fin run).
    fin: Option<u32>,
    child: Child,
    /// Killed or stopped by the fault plan: its exit is expected.
    planned_exit: bool,
    /// Its CPU time at the last reading, s (see [`cpu_use`]).
    cpu_s: Option<f64>,
}

/// What every start of a process needs, from the launch to the last fault-plan restart.
struct Launch<'a> {
    opts: &'a RunOptions,
    config_path: PathBuf,
    /// The fins' claims, handed to every process.
    claims: Vec<RawFd>,
    /// Several fins: the fins of the roles in `per_fin_roles`, each of which runs as one
    /// process per fin (`--fin <id>`, its results in `fins/<id>/`).
    per_fin: Vec<u32>,
    /// The plant emulator always; with [`RunOptions::per_fin_processes`] every fin role.
    per_fin_roles: Vec<Role>,
    printed: PrintedReports,
    /// The controller's `--follow` (the emulator, when both sources run).
    follow: Option<u32>,
    /// Several fins with a hardware driver: each device's fins (`fin-hw --fin <its first>`
    /// serves them, its results in that fin's `fins/<id>/`).
    hardware_devices: Vec<Vec<u32>>,
}

impl Launch<'_> {
    /// Where a process writes its results: the run directory, or a per-fin process's
    /// `fins/<id>/`.
    fn out_dir(&self, fin: Option<u32>) -> PathBuf {
        fin.map_or_else(|| self.opts.out.clone(), |id| finstack_data::summary::fin_dir(&self.opts.out, id))
    }

    fn spawn(
        &self,
        role: Role,
        fin: Option<u32>,
        extra: &[String],
    ) -> Result<(Proc, mpsc::Receiver<String>), RunError> {
        let name = role.process_name();
        let mut cmd = Command::new(&self.opts.exe);
        cmd.arg("service").arg(role.word());
        let out = self.out_dir(fin);
        cmd.arg("--config").arg(&self.config_path).arg("--out").arg(out).args(extra);
        if let Some(id) = fin {
            cmd.arg("--fin").arg(id.to_string());
        }
        if let (Role::Controller, Some(id)) = (role, self.follow) {
            cmd.arg("--follow").arg(id.to_string());
        }
        if let (Role::Bridge, Some(b)) = (role, &self.opts.bridge) {
            cmd.args(b.to_args());
        }
        if let (Role::Foxglove, Some(addr)) = (role, &self.opts.foxglove) {
            cmd.arg("--ws-listen").arg(addr.to_string());
        }
        cmd.stdout(Stdio::piped()).stdin(Stdio::null());
        let fds: Vec<String> = self.claims.iter().map(ToString::to_string).collect();
        cmd.env(finstack_stack::claim::CLAIM_FD_ENV, fds.join(","));
        // SIGTERM if the launcher dies, so that a service still shuts down cleanly; the fins'
        // claims live on in every process of the stack.
        let claims = self.claims.clone();
        let keep = move || claims.iter().try_for_each(|&fd| FinClaim::keep_open_in_child(fd));
        let mut child = child::spawn_with(&mut cmd, Signal::TERM, keep).map_err(|source| RunError::Spawn {
            process: name.into(),
            path: self.opts.exe.clone(),
            source,
        })?;
        let stdout = child.stdout.take().expect("piped");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok((Proc { name, fin, child, planned_exit: false, cpu_s: None }, rx))
    }

    fn start_one(&self, role: Role) -> Result<Proc, RunError> {
        self.start_one_with(role, None, &[])
    }

    fn start_one_with(&self, role: Role, fin: Option<u32>, extra: &[String]) -> Result<Proc, RunError> {
        let (mut p, lines) = self.spawn(role, fin, extra)?;
        let ready = wait_ready(&mut p, &lines);
        // keep draining its stdout so that the child never blocks on a full pipe, and keep a
        // report it prints because the run directory would not take it
        let printed = self.printed.clone();
        std::thread::spawn(move || lines.into_iter().for_each(|line| printed.take_line(&line)));
        match ready {
            Ok(()) => Ok(p),
            Err(e) => {
                child::kill(&mut p.child);
                Err(e)
            }
        }
    }

    /// The fin that names the `fin-hw` serving `fin`'s device (its `--fin`): the device's first.
    fn hardware_fin(&self, fin: u32) -> Option<u32> {
        self.hardware_devices.iter().find(|d| d.contains(&fin)).map(|d| d[0])
    }

    /// The `Proc::fin` a fault-plan step for `fin` acts on: the fin's own process, or for the
    /// hardware driver the one of the fin's device.
    fn process_fin(&self, process: &str, fin: u32) -> Option<u32> {
        if process == Role::Hardware.process_name() && !self.hardware_devices.is_empty() {
            self.hardware_fin(fin)
        } else {
            Some(fin)
        }
    }

    /// Starts `role`: one process, or for the plant of a several-fin run one per fin (only
    /// `fin` when given), and for its hardware driver one per device (only `fin`'s).
    fn start_role(&self, role: Role, fin: Option<u32>, procs: &mut Vec<Proc>) -> Result<(), RunError> {
        if role == Role::Hardware && !self.hardware_devices.is_empty() {
            let wanted = fin.map(|f| self.hardware_fin(f));
            for d in &self.hardware_devices {
                if wanted.is_none_or(|w| w == Some(d[0])) {
                    procs.push(self.start_one_with(role, Some(d[0]), &[])?);
                }
            }
            return Ok(());
        }
        if self.per_fin_roles.contains(&role) && !self.per_fin.is_empty() {
            for &id in self.per_fin.iter().filter(|&&id| fin.is_none_or(|f| f == id)) {
                procs.push(self.start_one_with(role, Some(id), &[])?);
            }
            return Ok(());
        }
        procs.push(self.start_one(role)?);
        Ok(())
    }

    /// Starts the logger, then the sentinels (one per core the stack uses, unless `[sentinel]
    /// enabled = false`), then the rest of the fin's processes in [`start_order`]. The logger
    /// comes first so that nothing is published before its subscriptions exist: a sentinel's
    /// stalls while the stack starts are recorded too, and `recorded + lost = sent` holds with
    /// no loss in a clean run.
    fn start_all(&self, cfg: &Config, procs: &mut Vec<Proc>) -> Result<(), RunError> {
        let (loggers, rest): (Vec<Role>, Vec<Role>) =
            start_order(self.opts.plant).into_iter().partition(|r| *r == Role::Logger);
        for role in loggers {
            self.start_role(role, None, procs)?;
        }
        if cfg.sentinel.enabled {
            for core in cfg.rt.stack_cores() {
                procs.push(self.start_one_with(Role::Sentinel, None, &["--core".to_string(), core.to_string()])?);
            }
        }
        if cfg.trace.enabled {
            procs.push(self.start_one(Role::Tracer)?);
        }
        if self.opts.bridge.is_some() {
            procs.push(self.start_one(Role::Bridge)?);
        }
        if self.opts.foxglove.is_some() {
            procs.push(self.start_one(Role::Foxglove)?);
            if let Some(url) = finstack_stack::foxglove::served_url(&self.opts.out).filter(|_| self.opts.progress) {
                eprintln!(
                    "finstack: live view at {url} (Foxglove or Lichtblick: Open connection → Foxglove WebSocket)"
                );
            }
        }
        for role in rest {
            self.start_role(role, None, procs)?;
        }
        Ok(())
    }

    /// Carries out one fault-plan step.
    fn inject(&self, cfg: &Config, fault: &Fault, procs: &mut Vec<Proc>) -> Result<FaultEvent, RunError> {
        let at_ns = finstack_rt::now_ns();
        // The live processes the step is for: the newest of its name (every fin's plant, or
        // the one fin's, in a several-fin run).
        let targets: Vec<usize> = {
            let live = |p: &Proc| p.name == fault.process && !p.planned_exit;
            let matching: Vec<usize> = (0..procs.len())
                .filter(|&i| {
                    live(&procs[i]) && fault.fin.is_none_or(|f| procs[i].fin == self.process_fin(fault.process, f))
                })
                .collect();
            let fins: std::collections::BTreeSet<Option<u32>> = matching.iter().map(|&i| procs[i].fin).collect();
            fins.into_iter().filter_map(|fin| matching.iter().rev().copied().find(|&i| procs[i].fin == fin)).collect()
        };
        let current = targets.first().copied();
        let pid = match fault.action {
            FaultAction::Kill | FaultAction::Term => {
                let sig = if fault.action == FaultAction::Kill { Signal::KILL } else { Signal::TERM };
                for &i in &targets {
                    procs[i].planned_exit = true;
                    let _ = child::signal(&procs[i].child, sig);
                }
                None
            }
            FaultAction::Unplug | FaultAction::Replug => {
                // Every device's driver, or the one of the step's fin.
                let sig = if fault.action == FaultAction::Unplug { Signal::USR1 } else { Signal::USR2 };
                for &i in &targets {
                    let _ = child::signal(&procs[i].child, sig);
                }
                None
            }
            FaultAction::Restart => {
                let role = Role::from_process_name(fault.process).expect("fault plans name stack processes");
                let before = procs.len();
                self.start_role(role, fault.fin, procs)?;
                procs.get(before).map(|p| p.child.id())
            }
            FaultAction::Stall => {
                let pid = current.map(|i| procs[i].child.id());
                match pid.map(|pid| finstack_rt::request_stall(pid, (fault.duration_ms * 1e6) as u64, fault.sleep)) {
                    Some(Ok(())) => {}
                    Some(Err(e)) => eprintln!("finstack: fault {fault}: {e}"),
                    None => eprintln!("finstack: fault {fault}: no controller running"),
                }
                pid
            }
            FaultAction::Hog => {
                let core = fault.core.expect("a hog names its core");
                let priority = fault.priority.unwrap_or(cfg.sentinel.priority);
                hog_core(core, priority, Duration::from_secs_f64(fault.duration_ms / 1e3));
                None
            }
        };
        eprintln!("finstack: fault {fault} carried out");
        Ok(FaultEvent { fault: fault.to_string(), at_ns, pid })
    }

    fn supervise(&self, cfg: &Config, procs: &mut Vec<Proc>) -> Result<Vec<FaultEvent>, RunError> {
        let start = Instant::now();
        let expected = Duration::from_secs_f64(cfg.loop_.duration_s + cfg.loop_.period_s);
        let mut progress = Progress::for_run(self.opts.progress, cfg.loop_.duration_s, expected);
        let mut plan: Vec<Fault> = self.opts.faults.clone();
        plan.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        let mut plan = plan.into_iter().peekable();
        let mut events = Vec::new();
        let mut cpu_read = Instant::now();
        loop {
            if cpu_read.elapsed() >= CPU_SAMPLE_EVERY {
                sample_cpu(procs);
                cpu_read = Instant::now();
            }
            if termination_requested() {
                eprintln!("finstack: stop requested; stopping the stack");
                return Ok(events);
            }
            while let Some(f) = plan.next_if(|f| start.elapsed().as_secs_f64() >= f.at_s) {
                events.push(self.inject(cfg, &f, procs)?);
            }
            let finished = self.check_exits(procs)?;
            let controller_alive =
                procs.iter_mut().any(|p| p.name == "fin-controller" && matches!(p.child.try_wait(), Ok(None)));
            // Done when the controller finished, or when it is gone for good (killed by the
            // plan with no step left that could bring it back).
            if !controller_alive && (finished || plan.peek().is_none()) {
                progress.finish();
                return Ok(events);
            }
            progress.tick();
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Looks at the processes that exited: whether the controller finished the run, or an
    /// exit that fails it.
    fn check_exits(&self, procs: &mut [Proc]) -> Result<bool, RunError> {
        let mut finished = false;
        let mut failed = None;
        for p in procs.iter_mut() {
            let Ok(Some(status)) = p.child.try_wait() else { continue };
            if p.planned_exit {
                continue;
            }
            // A controller that ran to the end but could not write its results printed its
            // report instead: the run is over, its summary says what is missing.
            let out = self.out_dir(p.fin);
            if p.name == "fin-controller"
                && (status.success()
                    || out.join("controller.json").is_file()
                    || self.printed.await_report("controller.json"))
            {
                finished = true;
            } else if p.name == "fin-sentinel" {
                // Its core goes unwatched: a miss there can no longer be shown to be the
                // platform's, and counts as the stack's.
                eprintln!("finstack: fin-sentinel exited ({status}); its core's misses count as the stack's");
                p.planned_exit = true;
            } else if p.name == "fin-logger" {
                // The recording failed (its own stderr line says why); the fin stays
                // controlled to the end of the run. The summary lists the loss.
                eprintln!("finstack: fin-logger exited ({status}); the stack runs on without a recording");
                p.planned_exit = true;
            } else if p.name == "fin-bridge" || p.name == "fin-foxglove" || p.name == "fin-tracer" {
                // Only remote viewers or the live view lose their feed; the loop never waits on them.
                eprintln!("finstack: {} exited ({status}); the stack runs on without it", p.name);
                p.planned_exit = true;
            } else if self.opts.keep_going && p.name != "fin-controller" {
                eprintln!("finstack: {} exited ({status}); keeping the stack running (--keep-going)", p.name);
                p.planned_exit = true;
            } else {
                failed = Some(RunError::UnexpectedExit { process: p.name.into(), status: status.to_string() });
            }
        }
        failed.map_or(Ok(finished), Err)
    }
}

/// `hog:core<N>`: a thread named `hog-core<N>`, pinned to `core` at SCHED_FIFO `priority`
/// (the sentinels' by default), spins for `length`, so that nothing of the stack's below it —
/// nor the sentinel, at equal priority and FIFO — runs there meanwhile. Started in the
/// background; the launcher goes on supervising.
fn hog_core(core: usize, priority: i32, length: Duration) {
    let request = finstack_rt::RtRequest {
        core: Some(core),
        fifo_priority: Some(priority),
        lock_memory: false,
        prefault_stack_bytes: 0,
        cpu_dma_latency_zero: false,
        require: false,
    };
    let hog = std::thread::Builder::new().name(format!("hog-core{core}"));
    let _ = hog.spawn(move || {
        match finstack_rt::setup(&request) {
            Ok((report, _guard)) if report.warnings.is_empty() => {}
            Ok((report, _guard)) => {
                eprintln!("finstack: hog of core {core}: {} — it is not a real hog", report.warnings.join("; "))
            }
            Err(e) => eprintln!("finstack: hog of core {core}: {e}"),
        }
        finstack_rt::burn_until_ns(finstack_rt::now_ns() + length.as_nanos() as u64);
    });
}

fn wait_ready(p: &mut Proc, lines: &mpsc::Receiver<String>) -> Result<(), RunError> {
    let end = Instant::now() + READY_TIMEOUT;
    loop {
        match lines.recv_timeout(Duration::from_millis(20)) {
            Ok(line) if line.starts_with(READY_PREFIX) => return Ok(()),
            Ok(line) => println!("{}: {line}", p.name),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {}
        }
        if let Ok(Some(status)) = p.child.try_wait() {
            return Err(RunError::NotReady { process: p.name.into(), why: format!("exited ({status})") });
        }
        if Instant::now() > end || termination_requested() {
            return Err(RunError::NotReady {
                process: p.name.into(),
                why: format!("no READY within {READY_TIMEOUT:?}"),
            });
        }
    }
}

/// The processes of a run in start order: the logger first, the controller last, once every
/// port it needs exists (the emulator before the hardware driver: both publish states). The
/// hardware drivers start after the valve driver, so that its start-up (above their SCHED_FIFO
/// priority, on the same `io_core` by default) does not run while a driver already times its
/// device's answers.
fn start_order(plant: PlantSource) -> Vec<Role> {
    Role::START_ORDER
        .into_iter()
        .filter(|r| *r != Role::Plant || plant.has_emulator())
        .flat_map(|r| match r {
            Role::Valve if plant.has_hardware() => vec![Role::Valve, Role::Hardware],
            r => vec![r],
        })
        .collect()
}

/// The config a run with `plant` uses: a hardware driver runs on hardware time, so the
/// controller (and an emulator beside it) free-run; `[hardware]` must fit the loop, and in
/// `both` the two sources need different ids.
fn config_for(cfg: &Config, plant: PlantSource) -> Result<Config, RunError> {
    let mut cfg = cfg.clone();
    if !plant.has_hardware() {
        return Ok(cfg);
    }
    let word = if plant == PlantSource::Both { "both" } else { "hardware" };
    cfg.hardware.check_fits_loop(&cfg.loop_).map_err(|error| RunError::Config { plant: word, error })?;
    if plant == PlantSource::Both && cfg.hardware.source_id == cfg.plant.source_id {
        let error = finstack_config::FieldError {
            field: "hardware.source_id".into(),
            value: cfg.hardware.source_id.to_string(),
            rule: format!("must differ from plant.source_id ({}): both sources publish states", cfg.plant.source_id),
        };
        return Err(RunError::Config { plant: word, error });
    }
    if cfg.plant.mode == finstack_config::PlantMode::Lockstep {
        eprintln!(
            "finstack: --plant {word} runs on hardware time: plant.mode = \"freerun\" for this run (config.toml records it)"
        );
        cfg.plant.mode = finstack_config::PlantMode::Freerun;
    }
    Ok(cfg)
}

/// Each process name's CPU ms per second of `wall`, summed over its instances: the live
/// ones read now, the ones that exited (the controller at the end of its run) at their last
/// reading, which [`sample_cpu`] takes every [`CPU_SAMPLE_EVERY`] while the stack runs.
fn cpu_use(procs: &mut [Proc], wall: Duration) -> std::collections::BTreeMap<String, f64> {
    sample_cpu(procs);
    let mut by_name = std::collections::BTreeMap::new();
    for p in procs.iter() {
        if let Some(s) = p.cpu_s {
            *by_name.entry(p.name.to_string()).or_insert(0.0) += s * 1000.0 / wall.as_secs_f64().max(1e-3);
        }
    }
    by_name
}

/// How often the supervisor reads its processes' CPU time.
const CPU_SAMPLE_EVERY: Duration = Duration::from_millis(100);

/// Reads the CPU time of every process still running.
fn sample_cpu(procs: &mut [Proc]) {
    for p in procs.iter_mut() {
        if matches!(p.child.try_wait(), Ok(None)) {
            if let Some(s) = finstack_rt::platform::cpu_time_s(Some(p.child.id())) {
                p.cpu_s = Some(s);
            }
        }
    }
}

/// Stops the started processes in shutdown order: controller, valve, plant or hardware
/// driver, bridge, the sentinels (they watch the whole run), then the logger, so that
/// nothing is published after its last drain, and the readers last.
fn stop_all(procs: &mut [Proc]) {
    // Every publisher before the logger, so that its last drain records what they sent last.
    for name in [
        "fin-controller",
        "fin-valve",
        "fin-plant",
        "fin-hw",
        "fin-bridge",
        "fin-sentinel",
        "fin-logger",
        "fin-foxglove",
        "fin-tracer",
    ] {
        for p in procs.iter_mut().filter(|p| p.name == name) {
            if let Stopped::Killed(_) = child::stop(&mut p.child, Target::Process, STOP_TIMEOUT) {
                eprintln!("finstack: {} did not stop within {STOP_TIMEOUT:?}; killing it", p.name);
            }
        }
    }
}

/// Runs the stack for `cfg` (already validated) and writes the run directory. Returns the
/// summary.
pub fn run_stack(cfg: &Config, opts: &RunOptions) -> Result<RunSummary, RunError> {
    let adjusted = config_for(cfg, opts.plant)?;
    let cfg = &adjusted;
    // Claim the fins before anything touches their topics or the run directory: a second
    // stack on the same prefix with any of these fins stops here.
    let claims = FinClaim::acquire_all(&cfg.ipc.prefix, &cfg.fin_ids(), "finstack run")?;
    let top_priority = if cfg.sentinel.enabled { cfg.sentinel.priority } else { cfg.rt.controller_priority };
    let refused = finstack_rt::preflight(top_priority, &cfg.rt.stack_cores());
    if cfg.rt.require_rt && !refused.is_empty() {
        return Err(RunError::RtRequired(finstack_rt::join_warnings(&refused)));
    }
    for w in &refused {
        eprintln!("finstack: WARNING: {w} — the stack runs, but its latency figures are not real-time figures");
    }
    let devices = if opts.plant.has_hardware() { cfg.hardware.devices(&cfg.fin_ids()) } else { Vec::new() };
    for map in &devices {
        // Every device must answer before anything starts (fin-hw checks again as it starts).
        let mut device = finstack_stack::device::open_map(cfg, map);
        let probe = finstack_stack::hardware::bring_up(device.as_mut());
        device.disconnect();
        if let Err(why) = probe {
            return Err(RunError::DeviceUnreachable { device: device.describe().to_string(), why });
        }
    }
    // The launcher, and whatever it starts that takes no core of its own (the tracer, the
    // tools), stay on the I/O core: off the controller's, where a process of the stack's own
    // in kernel code would hold the controller off (this kernel does not preempt kernel code).
    let _pinned = match finstack_rt::pin::ProcessPin::to_core(cfg.rt.io_core) {
        _ if opts.launcher_unpinned => None,
        Ok(p) => Some(p),
        Err(e) => {
            eprintln!("finstack: WARNING: pinning the launcher to the I/O core {}: {e}", cfg.rt.io_core);
            None
        }
    };
    std::fs::create_dir_all(&opts.out).map_err(|e| output_err(&opts.out, e))?;
    let config_path = opts.out.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml_string()).map_err(|e| output_err(&config_path, e))?;
    remove_previous_results(&opts.out);
    let follow = (opts.plant == PlantSource::Both).then_some(cfg.plant.source_id);
    let per_fin = if cfg.is_multi_fin() { cfg.fin_ids() } else { Vec::new() };
    let per_fin_roles = if opts.per_fin_processes {
        vec![Role::Plant, Role::Valve, Role::Controller, Role::Logger]
    } else {
        vec![Role::Plant]
    };
    let launch = Launch {
        opts,
        config_path,
        claims: claims.iter().map(FinClaim::raw_fd).collect(),
        per_fin,
        per_fin_roles,
        printed: PrintedReports::default(),
        follow,
        hardware_devices: if cfg.is_multi_fin() { devices.into_iter().map(|d| d.fins).collect() } else { Vec::new() },
    };
    let mut settings = finstack_rt::platform::PlatformSettings::read(cfg.rt.controller_core);
    let isolation = cfg.rt.isolate.then(|| finstack_rt::platform::Isolation::apply(cfg.rt.controller_core));
    if let Some(i) = &isolation {
        for r in &i.outcome().refused {
            eprintln!("finstack: WARNING: [rt] isolate: refused: {r}");
        }
    }
    let mut procs: Vec<Proc> = Vec::new();
    // what a killed launcher's stack left of its sent counts is no part of this run
    finstack_wire::tally::clear(&cfg.ipc.prefix);
    let steal_before = finstack_rt::platform::steal_ns_per_cpu();
    let started = Instant::now();
    let outcome = launch.start_all(cfg, &mut procs).and_then(|()| launch.supervise(cfg, &mut procs));
    let cpu = cpu_use(&mut procs, started.elapsed());
    stop_all(&mut procs);
    settings.isolate = isolation.map(finstack_rt::platform::Isolation::restore);
    let steal = finstack_rt::platform::steal_delta(&steal_before, &finstack_rt::platform::steal_ns_per_cpu());
    // every publisher's sent count, a killed one's included, beside the loggers' reports
    // (before the clean-up, which removes them once no node is left)
    if let Err(e) = finstack_wire::tally::collect(&cfg.ipc.prefix, &opts.out) {
        eprintln!("finstack: warning: cannot copy the sent counts into {}: {e}", opts.out.display());
    }
    // iceoryx2's per-prefix management segment goes only if finstack created it: with the
    // default prefix it may be shared with every other iceoryx2 application on the host.
    if let Err(e) = finstack_wire::ipc::clean_up_domain(&cfg.ipc.prefix) {
        eprintln!("finstack: warning: iceoryx2 clean-up of prefix {:?}: {e}", cfg.ipc.prefix);
    }
    drop(claims);
    let events = outcome?;
    let printed = launch.printed.snapshot();
    let mut summary = if opts.per_fin_processes && cfg.is_multi_fin() {
        crate::merge::merge_per_fin_results(cfg, &opts.out, &events, &printed)?
    } else {
        crate::merge::merge_results(cfg, &opts.out, &events, &printed)?
    };
    if let Some(p) = summary.platform.as_mut() {
        p.cpu_ms_per_s = cpu;
        p.settings = Some(settings);
    }
    if let Some(d) = summary.deadline.as_mut() {
        let cores: Vec<String> = cfg.rt.stack_cores().iter().map(ToString::to_string).collect();
        d.steal_ns_by_core = steal.into_iter().filter(|(cpu, _)| cores.contains(cpu)).collect();
    }
    let path = opts.out.join("summary.json");
    if let Err(e) = summary.write(&path) {
        // The disk is full, say: the summary still reaches the caller (and stdout), and says
        // that it is not in the run directory.
        let _ = std::fs::remove_file(&path);
        if let Some(f) = summary.faults.as_mut() {
            f.recording_errors.push(format!("{}: {e}", path.display()));
        }
    }
    Ok(summary)
}
