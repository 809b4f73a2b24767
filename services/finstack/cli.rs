// Long file: the whole command line, every subcommand's arguments beside its few lines of dispatch, reads best as one table.
//! The `finstack` command: check a config, simulate, run the stack, benchmark it, report.
//! (`services/finstack/main.rs` only calls [`main`].)

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use finstack::config::{Config, ConfigError};
use finstack::ops::bench::{BenchOptions, Load};
use finstack::ops::ipc_bench::{Placement, Transport};

#[derive(Parser)]
#[command(name = "finstack", version, about = "ESO + NLEF real-time control stack for a pneumatic soft bionic fin")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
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

#[derive(Subcommand)]
enum Cmd {
    /// Validate a config: prints `ok`, or every broken rule (exit 2).
    Check {
        #[command(flatten)]
        cfg: ConfigArg,
    },
    /// Simulate the closed loop in one process and write a run directory.
    Sim {
        #[command(flatten)]
        cfg: ConfigArg,
        /// Run directory (default: runs/<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Number of fins (overrides `[fins] count`): fins `[fin] id` onwards, each on its
        /// travelling-wave phase, written to `fins/<id>/trajectory.csv`.
        #[arg(long)]
        fins: Option<u32>,
        /// Do not write figures and report.html.
        #[arg(long)]
        no_report: bool,
    },
    /// Run the real-time stack (controller, valve driver, plant emulator, logger) as separate
    /// processes and write a run directory with latency histograms.
    Run {
        #[command(flatten)]
        cfg: ConfigArg,
        /// Run directory (default: runs/<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Number of fins (overrides `[fins] count`): one controller process for all of them
        /// (one release, N steps), one valve driver with a watchdog per fin, a plant emulator
        /// per fin and one logger; results per fin in `fins/<id>/`.
        #[arg(long)]
        fins: Option<u32>,
        /// With several fins: one process set per fin instead (controller, valve driver, plant
        /// emulator and logger each for one fin, results in `fins/<id>/`), as a lab starts them
        /// by hand with `--fin <id>`; the bench's reference layout.
        #[arg(long)]
        per_fin_processes: bool,
        /// No progress output.
        #[arg(long)]
        quiet: bool,
        /// Do not write figures and report.html.
        #[arg(long)]
        no_report: bool,
        /// Inject a fault: `<kill|term|restart>:<plant|valve|controller|logger|hardware>@<seconds>`
        /// after start, e.g. `--fault kill:plant@3 --fault restart:plant@4`; with the hardware
        /// driver also `unplug:hardware@S` / `replug:hardware@S` (the link to the device is
        /// dropped, then mended); `plant/<fin>` and `hardware/<fin>` act on one fin's process
        /// (for the hardware driver: the `fin-hw` of that fin's device, and so on every fin it
        /// serves); or a stall of known cause: `hog:core<N>@<s>+<ms>ms` (a
        /// SCHED_FIFO spinner takes core N: the platform's) or `stall:controller@<s>+<ms>ms`
        /// (the controller burns inside one cycle: the stack's own). Repeatable.
        #[arg(long = "fault", value_parser = parse_fault)]
        faults: Vec<finstack::ops::faults::Fault>,
        /// Keep running when a process other than the controller exits (reported in the
        /// summary); implied by --fault.
        #[arg(long)]
        keep_going: bool,
        /// What provides the fins' states: the plant emulator, the hardware drivers (one
        /// `fin-hw` per device of `[hardware]`'s per-fin map), or both (the controller follows the emulator until
        /// `finstack swap --to <hardware.source_id>`). `hardware` and `both` run freerun.
        #[arg(long, value_enum, default_value_t = finstack::ops::launcher::PlantSource::Emulator)]
        plant: finstack::ops::launcher::PlantSource,
        /// Record the kernel's trace of every miss (`[trace] enabled`; root and tracefs):
        /// `fin-tracer` writes `misses/k<k>.txt` with a verdict, and the verdicts feed each
        /// miss's cause. Without tracefs it says so and the run goes on.
        #[arg(long)]
        trace: bool,
        #[command(flatten)]
        bridge: finstack::stack::bridge::RunBridgeArgs,
        #[command(flatten)]
        foxglove: finstack::stack::foxglove::RunFoxgloveArgs,
    },
    /// Make a fin's controller follow another state source (hot swap), at a cycle boundary.
    /// Refused (exit 1, with the reason) when that source is not delivering valid, fresh
    /// states: the controller then keeps following its source.
    Swap {
        #[command(flatten)]
        cfg: ConfigArg,
        /// The fin (default: the config's `[fin] id`).
        #[arg(long)]
        fin: Option<u32>,
        /// The `source_id` of the plant emulator or hardware driver to follow.
        #[arg(long)]
        to: u32,
        /// How long to wait for the controller's answer, ms.
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
        /// Swap on a remote stack through its bridge (started with --bridge-allow-control).
        #[command(flatten)]
        remote: finstack::ops::remote::RemoteArgs,
    },
    /// Change live parameters of a running controller at a cycle boundary, all at once, e.g.
    /// `finstack set controller.k=60 reference.amplitude_mm=50`. Live: controller.k, b0, xi1,
    /// xi2, alpha, delta, u_max_v and, for a sine reference, reference.amplitude_mm,
    /// frequency_hz, offset_mm. Each value is checked by the config's rules (exit 2 when one
    /// is broken); k, b0, alpha, delta, u_max_v, amplitude and offset ramp over
    /// `controller.ramp_s`. Prints the cycle k from which the change applies.
    Set {
        #[command(flatten)]
        cfg: ConfigArg,
        /// The fin (default: the config's `[fin] id`).
        #[arg(long)]
        fin: Option<u32>,
        /// `key=value` assignments (config keys), at most 8.
        #[arg(required = true, value_name = "KEY=VALUE")]
        assignments: Vec<String>,
        /// How long to wait for the controller's answer, ms.
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
        /// Set on a remote stack through its bridge (started with --bridge-allow-control).
        #[command(flatten)]
        remote: finstack::ops::remote::RemoteArgs,
    },
    /// Feed a run's recording back through the controller's code (one process, no clock, no
    /// IPC) and compare u cycle by cycle with the recorded commands: every difference is 0 on
    /// an unchanged run (exit 1 names the first cycle that differs, with its inputs). With
    /// `--set` it shows what other parameters would have commanded on the same measurements.
    /// Writes `RUN_DIR/replay/`: replay.json, replay.csv, a figure of recorded and replayed u.
    Replay {
        /// A `finstack run` directory.
        run_dir: PathBuf,
        /// `key=value` live parameters to replay with instead of the run's, e.g.
        /// `--set controller.k=60` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Where to write (default: RUN_DIR/replay).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Figures (SVG + PNG) and a self-contained report.html for a run directory (sim, run or
    /// bench).
    Report {
        /// The run directory.
        dir: PathBuf,
    },
    /// Live terminal view of a running stack (an ordinary telemetry subscriber).
    Top {
        #[command(flatten)]
        cfg: ConfigArg,
        /// Fins to show, e.g. `--fins 0,1,2` (default: the config's fins, `[fin] id` onwards,
        /// `[fins] count` of them). Several fins are shown as a row each (mode, r, response
        /// p99, misses, a sparkline of r) beside a fin × time heat map of z.
        #[arg(long, value_delimiter = ',')]
        fins: Vec<u32>,
        /// Screen refresh interval, ms.
        #[arg(long, default_value_t = 250)]
        refresh_ms: u64,
        /// Show a remote stack through its bridge (`finstack run --bridge …` there).
        #[command(flatten)]
        remote: finstack::ops::remote::RemoteArgs,
        /// With --connect: no terminal; collect for this many seconds, then print one frame.
        #[arg(long, value_name = "SECONDS", requires = "connect")]
        snapshot_after: Option<f64>,
    },
    /// Record a remote stack through its bridge: the same recording.mcap and trajectory.csv
    /// as the stack's own logger writes (plus remote.json with the counts and latencies).
    Record {
        #[command(flatten)]
        cfg: ConfigArg,
        #[command(flatten)]
        remote: finstack::ops::remote::RemoteArgs,
        /// The directory to write.
        #[arg(long)]
        out: PathBuf,
        /// The fins to record (default: the config's, `[fin] id` and `[fins] count`).
        #[arg(long, value_delimiter = ',')]
        fins: Vec<u32>,
        /// Stop after this many seconds (default: at SIGINT/SIGTERM).
        #[arg(long, value_name = "SECONDS")]
        duration: Option<f64>,
        /// Stop by itself half a second after every fin's last cycle.
        #[arg(long)]
        until_last: bool,
    },
    /// Live view of a remote stack in Foxglove, through its bridge: the same read-only
    /// WebSocket server as `finstack run --foxglove` (channels `/fin/<id>/<topic>`,
    /// `/fin/<id>/deadline_miss`, `/host/<core>/stall`, CDR with the recording's schemas).
    /// Prints `finstack foxglove: serving ws://HOST:PORT` on stderr.
    Foxglove {
        #[command(flatten)]
        cfg: ConfigArg,
        #[command(flatten)]
        remote: finstack::ops::remote::RemoteArgs,
        /// Address of the WebSocket server, `<ip>:<port>` (port 0: the system picks one).
        #[arg(long, value_name = "ADDR", default_value = finstack::stack::foxglove::DEFAULT_ADDR)]
        listen: String,
        /// The fins to show, e.g. `--fin 0 --fin 1` or `--fin 0,1` (default: the config's,
        /// `[fin] id` and `[fins] count`).
        #[arg(long, value_delimiter = ',', value_name = "N")]
        fin: Vec<u32>,
        /// Stop after this many seconds (default: at SIGINT/SIGTERM).
        #[arg(long, value_name = "SECONDS")]
        duration: Option<f64>,
    },
    /// Export a run directory's recording for other tools.
    Export {
        /// The run directory (holding recording.mcap).
        dir: PathBuf,
        /// One CSV per topic (`<topic>.csv` in the run directory).
        #[arg(long)]
        csv: bool,
    },
    /// Jitter benchmark: platform baseline (built-in timer loop, then cyclictest) and the full
    /// stack in alternating pairs, every miss the platform's, the stack's or unexplained, with
    /// its evidence, optional stress-ng load, the IPC hop comparison and the IPC ping-pong.
    Bench {
        #[command(flatten)]
        cfg: ConfigArg,
        /// Output directory (default: runs/bench-<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Length of each stack phase, seconds.
        #[arg(long, default_value_t = 10.0)]
        duration: f64,
        /// Length of each baseline and each cyclictest phase, seconds (default: --duration).
        #[arg(long)]
        baseline_duration: Option<f64>,
        /// Instead of baseline/stack pairs, A/B pairs of two stack variants: `sentinel` (with
        /// and without the sentinels: their cost), `valve-placement` (valve driver on the I/O
        /// core or on the controller's), `trace` (without and with `fin-tracer`: its cost),
        /// `pinning` (the launcher on the I/O core or on every core) or `sentinel-offset` (the
        /// sentinels' releases off the controller's or on them).
        #[arg(long, value_enum)]
        compare: Option<finstack::ops::bench::Compare>,
        /// Loop rate, Hz (the plant emulator free-runs at the same rate).
        #[arg(long, default_value_t = 100.0)]
        rate: f64,
        /// Load generated by stress-ng while measuring.
        #[arg(long, value_enum, default_value_t = Load::None)]
        load: Load,
        /// Baseline/stack pairs.
        #[arg(long, default_value_t = 3)]
        pairs: u32,
        /// Samples per transport in the IPC hop comparison, and timed round trips per placement
        /// in the IPC ping-pong (0 skips both).
        #[arg(long, default_value_t = 2000)]
        ipc_samples: u64,
        /// Send rate of the IPC hop comparison, Hz.
        #[arg(long, default_value_t = 1000.0)]
        ipc_rate: f64,
        /// Cost growth with fins, e.g. `--fins 1,4,12`: per pair the platform baseline, then
        /// each fin count twice — one controller process for every fin (`fins-<N>`), and a
        /// process set per fin (`fins-<N>-per-fin`) — the two alternating which goes first.
        #[arg(long, value_delimiter = ',')]
        fins: Vec<u32>,
        /// No progress output.
        #[arg(long)]
        quiet: bool,
    },
    /// One process of the stack (started by `finstack run`; the `fin-*` binaries run the same
    /// code): `controller`, `valve`, `plant`, `logger`, `hardware`, or `sentinel --core N`.
    #[command(hide = true)]
    Service {
        /// Which process.
        #[arg(value_enum)]
        role: finstack::stack::process::Role,
        #[command(flatten)]
        args: finstack::stack::process::ProcessArgs,
        /// Plant only: override `[plant] source_id` (run a second emulator beside the first).
        #[arg(long)]
        source_id: Option<u32>,
        /// Sentinel only: the core to watch (required).
        #[arg(long)]
        core: Option<usize>,
        #[command(flatten)]
        bridge: finstack::stack::bridge::BridgeArgs,
        #[command(flatten)]
        foxglove: finstack::stack::foxglove::FoxgloveArgs,
    },
    /// Receiver side of the IPC hop comparison (started by `finstack bench`).
    #[command(hide = true)]
    IpcHopReceiver {
        #[command(flatten)]
        cfg: ConfigArg,
        #[arg(long, value_enum)]
        transport: Transport,
        #[arg(long)]
        samples: u64,
        #[arg(long)]
        socket: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Ponger side of the IPC ping-pong (started by `finstack bench`).
    #[command(hide = true)]
    IpcPong {
        #[command(flatten)]
        cfg: ConfigArg,
        #[arg(long, value_enum)]
        placement: Placement,
        /// Round trips to answer, warm-up included.
        #[arg(long)]
        round_trips: u64,
    },
}

fn parse_fault(s: &str) -> Result<finstack::ops::faults::Fault, String> {
    s.parse()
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
fn prepare_out_dir(out: &std::path::Path) -> Result<(), ExitCode> {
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

fn check(arg: &ConfigArg) -> Result<(), ExitCode> {
    match arg.load() {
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

fn usage_error(msg: &str) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::from(2)
}

fn failure(e: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {e}");
    ExitCode::FAILURE
}

fn report(dir: &std::path::Path) -> Result<(), ExitCode> {
    let files = finstack::view::report::write_report(dir).map_err(failure)?;
    println!("report: {} ({} figures)", files.html.display(), files.figures.len());
    Ok(())
}

fn default_out(out: Option<PathBuf>, name: &str) -> PathBuf {
    out.unwrap_or_else(|| PathBuf::from("runs").join(name))
}

fn exe() -> PathBuf {
    std::env::current_exe().unwrap_or_else(|_| PathBuf::from("finstack"))
}

/// Parses the command line and runs the command.
pub fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Cmd::Service { role: finstack::stack::process::Role::Bridge, args, bridge, .. } => {
            return finstack::stack::service::run_bridge(&args, &bridge)
        }
        Cmd::Service { role: finstack::stack::process::Role::Foxglove, args, foxglove, .. } => {
            return finstack::stack::service::run_foxglove(&args, &foxglove)
        }
        Cmd::Service { role, args, source_id, core, .. } => {
            return finstack::stack::service::run(role, &args, finstack::stack::service::RoleArgs { source_id, core })
        }
        Cmd::Check { cfg } => check(&cfg),
        Cmd::Sim { cfg, out, fins, no_report } => load_fins(&cfg, fins).and_then(|cfg| {
            let out = default_out(out, &cfg.name);
            prepare_out_dir(&out)?;
            let summary = finstack::data::sim_dir::write(&cfg, &out, |_, _| {})
                .map_err(|e| failure(format!("writing {}: {e}", out.display())))?;
            print!("{}", finstack::view::summary_text::tracking_text(&summary));
            if !no_report {
                report(&out)?;
            }
            println!("wrote {}", out.display());
            Ok(())
        }),
        Cmd::Report { dir } => report(&dir),
        Cmd::Run {
            cfg,
            out,
            fins,
            per_fin_processes,
            quiet,
            no_report,
            faults,
            keep_going,
            plant,
            trace,
            bridge,
            foxglove,
        } => {
            load_fins(&cfg, fins).and_then(|mut cfg| {
                cfg.trace.enabled |= trace;
                let runs = |process: &str| match process {
                    "fin-hw" => plant.has_hardware(),
                    "fin-plant" => plant.has_emulator(),
                    _ => true,
                };
                finstack::ops::faults::check_plan(&cfg, &faults, runs).map_err(|e| usage_error(&e.to_string()))?;
                let bridge = bridge.bridge_args().map_err(|e| usage_error(&e.to_string()))?;
                let foxglove = foxglove.address().map_err(|e| usage_error(&format!("--foxglove: {e}")))?;
                if foxglove.is_some() && cfg.rt.io_core == cfg.rt.controller_core {
                    let e = finstack::stack::foxglove::FoxgloveError::ControllerCore { core: cfg.rt.io_core };
                    return Err(usage_error(&format!("--foxglove: {e}")));
                }
                if let Some(f) = faults.iter().find(|f| f.process == "fin-bridge" && bridge.is_none()) {
                    return Err(usage_error(&format!("--fault {f}: this run has no fin-bridge (see --bridge)")));
                }
                let out = default_out(out, &cfg.name);
                prepare_out_dir(&out)?;
                finstack::rt::install_termination_handler();
                let exe = exe();
                let opts = finstack::ops::launcher::RunOptions {
                    out,
                    exe,
                    progress: !quiet,
                    keep_going: keep_going || !faults.is_empty(),
                    faults,
                    plant,
                    per_fin_processes,
                    bridge,
                    foxglove,
                    launcher_unpinned: false,
                };
                let summary = finstack::ops::launcher::run_stack(&cfg, &opts).map_err(|e| match e {
                    finstack::ops::launcher::RunError::RtRequired(_)
                    | finstack::ops::launcher::RunError::Config { .. } => usage_error(&e.to_string()),
                    other => failure(other),
                })?;
                print!("{}", finstack::view::summary_text::run_table(&summary));
                let errors = summary.recording_errors();
                if let Some(first) = errors.first() {
                    // Not all of the run reached the disk: the whole summary goes to stdout, and
                    // the run fails with the one line that names the file and the disk.
                    if !opts.out.join("summary.json").exists() {
                        println!("{}", serde_json::to_string_pretty(&summary).expect("summary serialises"));
                    }
                    let more =
                        if errors.len() > 1 { format!(" (and {} more)", errors.len() - 1) } else { String::new() };
                    return Err(failure(format!("the run directory is incomplete: {first}{more}")));
                }
                if !no_report {
                    report(&opts.out)?;
                }
                println!("wrote {}", opts.out.display());
                Ok(())
            })
        }
        Cmd::Bench {
            cfg,
            out,
            duration,
            baseline_duration,
            compare,
            rate,
            load: profile,
            pairs,
            ipc_samples,
            ipc_rate,
            fins,
            quiet,
        } => load(&cfg).and_then(|cfg| {
            if let Some(n) = fins.iter().find(|&&n| n == 0 || n > finstack::config::MAX_FINS) {
                return Err(usage_error(&format!(
                    "--fins {n}: each count must be in 1..={}",
                    finstack::config::MAX_FINS
                )));
            }
            if !fins.is_empty() && compare.is_some() {
                return Err(usage_error("--fins and --compare: choose one"));
            }
            if !(duration.is_finite() && duration > 0.0) {
                return Err(usage_error(&format!("--duration = {duration}: must be > 0 seconds")));
            }
            if let Some(d) = baseline_duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
                return Err(usage_error(&format!("--baseline-duration = {d}: must be > 0 seconds")));
            }
            let max_rate = 1.0 / finstack::config::MIN_PERIOD_S;
            if !(rate.is_finite() && rate > 0.0 && rate <= max_rate) {
                return Err(usage_error(&format!("--rate = {rate}: must satisfy 0 < rate <= {max_rate} Hz")));
            }
            if pairs == 0 {
                return Err(usage_error("--pairs = 0: must be at least 1"));
            }
            if !(ipc_rate.is_finite() && ipc_rate > 0.0) {
                return Err(usage_error(&format!("--ipc-rate = {ipc_rate}: must be > 0 Hz")));
            }
            finstack::rt::install_termination_handler();
            let opts = BenchOptions {
                out: default_out(out, &format!("bench-{}", cfg.name)),
                duration_s: duration,
                rate_hz: rate,
                load: profile,
                pairs,
                baseline_duration,
                compare,
                ipc_samples,
                ipc_rate_hz: ipc_rate,
                finstack_exe: exe(),
                progress: !quiet,
                fins,
            };
            let report = finstack::ops::bench::run_bench(&cfg, &opts).map_err(failure)?;
            print!("{}", finstack::ops::bench::bench_table(&report));
            println!("wrote {}", opts.out.display());
            Ok(())
        }),
        Cmd::Swap { cfg, fin, to, timeout_ms, remote } => load(&cfg).and_then(|mut cfg| {
            cfg.fin.id = fin.unwrap_or(cfg.fin.id);
            use finstack::ops::swap::SwapOutcome;
            let timeout = std::time::Duration::from_millis(timeout_ms);
            let outcome = if remote.connect.is_some() {
                finstack::ops::remote::swap(&remote, &cfg, cfg.fin.id, to, timeout).map_err(failure)?
            } else {
                finstack::ops::swap::swap_source(&cfg, to, timeout).map_err(failure)?
            };
            match outcome {
                SwapOutcome::Switched { k } => {
                    println!("fin {} now follows source {to} (from cycle k = {k})", cfg.fin.id)
                }
                SwapOutcome::AlreadyFollowing { k } => {
                    println!("fin {} already follows source {to} (at cycle k = {k})", cfg.fin.id)
                }
            }
            Ok(())
        }),
        Cmd::Set { cfg, fin, assignments, timeout_ms, remote } => load(&cfg).and_then(|mut cfg| {
            cfg.fin.id = fin.unwrap_or(cfg.fin.id);
            let changes = parse_assignments(&assignments)?;
            cfg.with_live_changes(&changes).map_err(report_config_error)?;
            let timeout = std::time::Duration::from_millis(timeout_ms);
            let k = if remote.connect.is_some() {
                finstack::ops::set::set_params_remote(&remote, cfg.fin.id, &changes, timeout).map_err(failure)?
            } else {
                finstack::ops::set::set_params(&cfg, &changes, timeout).map_err(failure)?
            };
            let what: Vec<String> = changes.iter().map(|c| format!("{} = {}", c.param, c.value)).collect();
            println!("fin {}: {} (from cycle k = {k})", cfg.fin.id, what.join(", "));
            Ok(())
        }),
        Cmd::Replay { run_dir, set, out } => (|| {
            let changes = parse_assignments(&set)?;
            let report = finstack::ops::replay::replay(&run_dir, &changes, out.as_deref()).map_err(|e| match e {
                finstack::ops::replay::ReplayError::Config { source, .. } => report_config_error(source),
                other => failure(other),
            })?;
            let out = out.unwrap_or_else(|| run_dir.join("replay"));
            for f in &report.fins {
                let mut line = format!("fin {}: {} cycles replayed", f.fin, f.cycles);
                if f.controllers > 1 {
                    line += &format!(" ({} controller instances)", f.controllers);
                }
                if f.differing == 0 {
                    line += ", Δu = 0 on every one";
                } else {
                    line += &format!(", {} differ (max |Δu| = {:.6} V)", f.differing, f.max_abs_du_v);
                }
                println!("{line}");
                if let (Some(c), true) = (f.first_difference, changes.is_empty()) {
                    println!(
                        "  first difference at k = {}: z = {} mm, z_d = {} mm, ẑ1 = {}, ẑ2 = {}, flags = {:#x}: recorded u = {} V, replayed u = {} V",
                        c.k, c.y_mm, c.z_d_mm, c.z1_hat_mm, c.z2_hat, c.flags, c.u_recorded_v, c.u_replayed_v
                    );
                }
            }
            println!("wrote {}", out.display());
            if changes.is_empty() && !report.exact() {
                return Err(failure("the replay does not reproduce the recorded commands"));
            }
            Ok(())
        })(),
        Cmd::Top { cfg, fins, refresh_ms, remote, snapshot_after } => load(&cfg).and_then(|cfg| {
            let fins = if fins.is_empty() { cfg.fin_ids() } else { fins };
            let refresh = std::time::Duration::from_millis(refresh_ms);
            let (core, deadline) = (cfg.rt.controller_core, cfg.loop_.deadline_ns());
            let shown = if remote.connect.is_some() {
                let snapshot = match snapshot_after {
                    Some(s) if !(s.is_finite() && s > 0.0 && s <= 3600.0) => {
                        return Err(usage_error(&format!("--snapshot-after = {s}: must satisfy 0 < s <= 3600")))
                    }
                    Some(s) => Some((std::time::Duration::from_secs_f64(s), 120, 14)),
                    None => None,
                };
                finstack::view::top::TopState::new(&fins).and_then(|state| {
                    let state = state.with_timing(core, deadline);
                    finstack::ops::remote::top(&remote, state, refresh, snapshot)
                })
            } else {
                finstack::view::top::run_top(&cfg.ipc.prefix, &fins, refresh, core, deadline)
            };
            shown.map_err(|e| {
                use finstack::view::top::TopError;
                match e {
                    TopError::NoFins | TopError::DuplicateFin(_) | TopError::InvalidRefresh(_) => {
                        usage_error(&e.to_string())
                    }
                    other => failure(other),
                }
            })
        }),
        Cmd::Record { cfg, remote, out, fins, duration, until_last } => load(&cfg).and_then(|cfg| {
            if remote.connect.is_none() {
                return Err(usage_error(
                    "finstack record: --connect <endpoint> is required (the bridge of the stack to record)",
                ));
            }
            if let Some(d) = duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
                return Err(usage_error(&format!("--duration = {d}: must be > 0 seconds")));
            }
            let fins = if fins.is_empty() { cfg.fin_ids() } else { fins };
            prepare_out_dir(&out)?;
            let report = finstack::ops::remote::record(
                &remote,
                &fins,
                &out,
                duration.map(std::time::Duration::from_secs_f64),
                until_last,
                cfg.recording.encoding,
            )
            .map_err(failure)?;
            let total: u64 = report.recorded.values().sum();
            println!("recorded {total} messages from {} into {}", report.endpoint, out.display());
            Ok(())
        }),
        Cmd::Foxglove { cfg, remote, listen, fin, duration } => load(&cfg).and_then(|cfg| {
            if remote.connect.is_none() {
                return Err(usage_error(
                    "finstack foxglove: --connect <endpoint> is required (the bridge of the stack to view; \
                     for this machine's stack: finstack run --foxglove ADDR)",
                ));
            }
            let listen: finstack::stack::foxglove::LiveAddr =
                listen.parse().map_err(|e| usage_error(&format!("--listen: {e}")))?;
            if let Some(d) = duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
                return Err(usage_error(&format!("--duration = {d}: must be > 0 seconds")));
            }
            let fins = if fin.is_empty() { cfg.fin_ids() } else { fin };
            let duration = duration.map(std::time::Duration::from_secs_f64);
            let report = finstack::ops::foxglove_remote::serve(&remote, &fins, &listen, duration).map_err(failure)?;
            println!(
                "served {} messages to {} client(s) ({} undecodable) from {}",
                report.served, report.clients_seen, report.undecodable, report.source
            );
            Ok(())
        }),
        Cmd::Export { dir, csv } => {
            if !csv {
                Err(usage_error("finstack export: choose a format (--csv)"))
            } else {
                finstack::view::export::export_csv(&dir).map_err(failure).map(|files| {
                    files.iter().for_each(|f| println!("wrote {}", f.display()));
                })
            }
        }
        Cmd::IpcHopReceiver { cfg, transport, samples, socket, out } => load(&cfg).and_then(|cfg| {
            finstack::ops::ipc_bench::receive(&cfg, transport, samples, &socket, &out).map_err(failure)
        }),
        Cmd::IpcPong { cfg, placement, round_trips } => {
            load(&cfg).and_then(|cfg| finstack::ops::ipc_bench::pong(&cfg, placement, round_trips).map_err(failure))
        }
    };
    result.err().unwrap_or(ExitCode::SUCCESS)
}
