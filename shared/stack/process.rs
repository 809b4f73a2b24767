//! What every stack process shares: its command line, config loading with overrides, the
//! readiness line the launcher waits for, and the report file it leaves in the run directory.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use finstack_config::{Config, ConfigError};
use finstack_rt::{RtReport, RtRequest};

/// The line a process prints on stdout once every port is open and it is ready for the first
/// release: `READY <process> <pid>`.
pub const READY_PREFIX: &str = "READY";

/// Command line shared by `fin-controller`, `fin-valve`, `fin-plant`, `fin-logger` and `fin-hw`.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    /// Config file (TOML); the embedded config/default.toml when omitted.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory for this process's report, histograms and recordings.
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    /// Override `[ipc] prefix` (isolates stacks and tests from each other).
    #[arg(long)]
    pub ipc_prefix: Option<String>,
    /// Drive fin <id> alone (`[fin] id = id`, `[fins] count = 1`): a per-fin process.
    #[arg(long)]
    pub fin: Option<u32>,
    /// Controller only: follow this state source from the start (waiting for it), instead of
    /// the first one that delivers (`finstack run --plant both` starts on the emulator).
    #[arg(long)]
    pub follow: Option<u32>,
}

impl ProcessArgs {
    /// Loads the config, applies the overrides and validates the result.
    pub fn load(&self) -> Result<Config, ConfigError> {
        Config::load_with(self.config.as_deref(), |cfg| {
            if let Some(p) = &self.ipc_prefix {
                cfg.ipc.prefix = p.clone();
            }
            if let Some(f) = self.fin {
                *cfg = cfg.for_fin(f);
            }
        })
    }

    /// Like [`ProcessArgs::load`], printing the error and returning exit code 2 on failure.
    pub fn load_or_exit(&self, process: &str) -> Result<Config, ExitCode> {
        self.load().map_err(|e| {
            eprintln!("{process}: invalid config: {}", e.to_string().replace('\n', "; "));
            ExitCode::from(2)
        })
    }
}

/// Prints the readiness line and flushes stdout.
pub fn announce_ready(process: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{READY_PREFIX} {process} {}", std::process::id());
    let _ = out.flush();
}

/// Prints real-time set-up warnings loudly on stderr.
pub fn warn_rt(process: &str, rt: &RtReport) {
    for w in &rt.warnings {
        eprintln!("{process}: WARNING: {w} — latency figures of this run are not real-time figures");
    }
}

/// The real-time request of one of the stack's processes.
pub fn rt_request(cfg: &Config, core: usize, fifo_priority: Option<i32>) -> RtRequest {
    RtRequest {
        core: Some(core),
        fifo_priority,
        lock_memory: true,
        prefault_stack_bytes: 512 * 1024,
        cpu_dma_latency_zero: fifo_priority.is_some(),
        require: cfg.rt.require_rt,
    }
}

/// The line a process prints on stdout when its report cannot be written to the run
/// directory (a full disk): `REPORT <file name> <compact JSON>`; the launcher keeps it.
pub const REPORT_PREFIX: &str = "REPORT";

/// Writes `value` as pretty JSON to `dir/name`. When that fails (a full disk, say), the report
/// goes to stdout as a [`REPORT_PREFIX`] line, so that the launcher still has it, and the
/// error is returned.
pub fn write_report<T: serde::Serialize>(dir: &Path, name: &str, value: &T) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(std::io::Error::other)?;
    let written = std::fs::create_dir_all(dir).and_then(|()| std::fs::write(dir.join(name), text + "\n"));
    if written.is_err() {
        let _ = std::fs::remove_file(dir.join(name));
        let compact = serde_json::to_string(value).map_err(std::io::Error::other)?;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{REPORT_PREFIX} {name} {compact}");
        let _ = out.flush();
    }
    written
}

/// Prints a runtime error and returns exit code 1.
pub fn fail(process: &str, what: impl std::fmt::Display) -> ExitCode {
    eprintln!("{process}: error: {what}");
    ExitCode::FAILURE
}

/// Which stack process is starting: decides its core and scheduling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    /// `fin-controller`: `[rt] controller_core`, SCHED_FIFO `controller_priority`.
    Controller,
    /// `fin-valve`: `[rt] io_core`, SCHED_FIFO `valve_priority`.
    Valve,
    /// `fin-plant`: `[rt] io_core`, SCHED_FIFO `plant_priority`.
    Plant,
    /// `fin-logger`: `[rt] io_core`, SCHED_OTHER.
    Logger,
    /// `fin-sentinel`: one per core the stack uses (`--core`), SCHED_FIFO `[sentinel]
    /// priority`, above every other role. Not a fin's process: it watches a core.
    Sentinel,
    /// `fin-hw`: the hardware driver, `[rt] io_core`, SCHED_FIFO `hardware_priority`.
    Hardware,
    /// `fin-bridge`: the stack on Zenoh, `[rt] io_core`, SCHED_OTHER (`finstack run --bridge`).
    Bridge,
    /// `fin-foxglove`: the live view's WebSocket server, `[rt] io_core`, SCHED_OTHER
    /// (`finstack run --foxglove`); never on the controller's core.
    Foxglove,
    /// `fin-tracer`: the kernel trace of each miss, `[rt] io_core`, SCHED_OTHER
    /// (`finstack run --trace`, [`crate::tracer`]).
    Tracer,
}

impl Role {
    /// Every role of a fin's stack, in start order (the controller last, once every port it
    /// needs exists). The sentinels start before them, one per core.
    pub const START_ORDER: [Role; 4] = [Role::Logger, Role::Plant, Role::Valve, Role::Controller];

    /// The name the process runs under (`ps`, reports, fault plans).
    pub fn process_name(self) -> &'static str {
        match self {
            Role::Controller => "fin-controller",
            Role::Valve => "fin-valve",
            Role::Plant => "fin-plant",
            Role::Logger => "fin-logger",
            Role::Sentinel => "fin-sentinel",
            Role::Hardware => "fin-hw",
            Role::Bridge => "fin-bridge",
            Role::Foxglove => "fin-foxglove",
            Role::Tracer => "fin-tracer",
        }
    }

    /// The word of `finstack service <role>`.
    pub fn word(self) -> &'static str {
        match self {
            Role::Controller => "controller",
            Role::Valve => "valve",
            Role::Plant => "plant",
            Role::Logger => "logger",
            Role::Sentinel => "sentinel",
            Role::Hardware => "hardware",
            Role::Bridge => "bridge",
            Role::Foxglove => "foxglove",
            Role::Tracer => "tracer",
        }
    }

    /// The role of a process name (`fin-plant` → `Plant`).
    pub fn from_process_name(name: &str) -> Option<Role> {
        Self::START_ORDER
            .into_iter()
            .chain([Role::Hardware, Role::Bridge, Role::Foxglove, Role::Tracer])
            .find(|r| r.process_name() == name)
    }

    /// The real-time request of this role under `cfg` (a sentinel's: the one on the
    /// controller's core; [`crate::sentinel::rt_request`] gives any core's).
    pub fn rt_request(self, cfg: &Config) -> RtRequest {
        let rt = &cfg.rt;
        match self {
            Role::Controller => rt_request(cfg, rt.controller_core, Some(rt.controller_priority)),
            Role::Valve => rt_request(cfg, rt.valve_core(), Some(rt.valve_priority)),
            Role::Plant => rt_request(cfg, rt.io_core, Some(rt.plant_priority)),
            Role::Logger => rt_request(cfg, rt.io_core, None),
            Role::Hardware => rt_request(cfg, rt.io_core, Some(rt.hardware_priority)),
            Role::Sentinel => crate::sentinel::rt_request(cfg, rt.controller_core),
            // Ordinary processes: no FIFO, no memory lock (Zenoh's and the WebSocket server's
            // runtimes map as they go).
            Role::Bridge | Role::Foxglove | Role::Tracer => {
                RtRequest { lock_memory: false, prefault_stack_bytes: 0, ..rt_request(cfg, rt.io_core, None) }
            }
        }
    }
}

/// What a started process holds on to: its config and the real-time set-up it obtained.
#[derive(Debug)]
pub struct Started {
    /// The validated config (with the command-line overrides).
    pub cfg: Config,
    /// The scheduling and memory set-up obtained.
    pub rt: RtReport,
    /// Keeps `/dev/cpu_dma_latency` held.
    pub guard: finstack_rt::RtGuard,
}

/// The common start of every stack process: load and validate the config (exit 2 on a bad
/// one), install the SIGINT/SIGTERM flag, apply the role's real-time set-up and warn loudly
/// about anything refused (exit 2 when `require_rt` and refused: the deployment does not
/// meet the config).
pub fn start(process: &str, args: &ProcessArgs, role: Role) -> Result<Started, ExitCode> {
    start_with(process, args, |cfg| role.rt_request(cfg))
}

/// [`start`] with the real-time request `request` makes of the config (a sentinel's, for
/// the core on its command line).
pub fn start_with(
    process: &str,
    args: &ProcessArgs,
    request: impl FnOnce(&Config) -> RtRequest,
) -> Result<Started, ExitCode> {
    let cfg = args.load_or_exit(process)?;
    finstack_wire::ipc::quiet_iceoryx2_logging();
    finstack_rt::install_termination_handler();
    let (rt, guard) = finstack_rt::setup(&request(&cfg)).map_err(|e| {
        eprintln!("{process}: error: {e} (the config sets rt.require_rt = true)");
        ExitCode::from(2)
    })?;
    warn_rt(process, &rt);
    Ok(Started { cfg, rt, guard })
}
