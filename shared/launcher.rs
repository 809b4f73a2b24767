//! `finstack run`: starts the four processes of one fin from one config, supervises them and
//! merges what they measured into the run directory (DESIGN.md §2, §6).
//!
//! Start order is logger, plant, valve driver, controller; each must print its `READY` line
//! before the next starts, so every port exists before the first release. An unexpected exit
//! stops the rest (controller first, so the valves vent) and fails the run. SIGINT/SIGTERM
//! stops everything in order — controller, valve driver (vents), plant, logger (flushes
//! last) — and still writes the summary.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::controller::ControllerReport;
use crate::latency::LatencyFigures;
use crate::metrics::TrackingFigures;
use crate::plant_emulator::PlantReport;
use crate::platform::HostInfo;
use crate::process::READY_PREFIX;
use crate::recorder::LoggerReport;
use crate::reference::Reference;
use crate::rt::{termination_requested, RtReport};
use crate::summary::RunSummary;
use crate::trajectory::read_trajectory;
use crate::valve_driver::ValveReport;

/// How long a process may take to print `READY`.
pub const READY_TIMEOUT: Duration = Duration::from_secs(15);
/// How long a process may take to exit after SIGTERM before it is killed.
pub const STOP_TIMEOUT: Duration = Duration::from_secs(5);

/// The process binaries, in start order.
pub const PROCESSES: [&str; 4] = ["fin-logger", "fin-plant", "fin-valve", "fin-controller"];

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A binary could not be started.
    #[error("cannot start {process} ({path}): {source}")]
    Spawn {
        /// Process name.
        process: String,
        /// Binary path.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// A process did not become ready.
    #[error("{process} did not become ready: {why}")]
    NotReady {
        /// Process name.
        process: String,
        /// What happened instead.
        why: String,
    },
    /// A process exited while the run was going on.
    #[error("{process} exited unexpectedly ({status}); the stack was stopped and the valves vented")]
    UnexpectedExit {
        /// Process name.
        process: String,
        /// Its exit status.
        status: String,
    },
    /// The results could not be read or written.
    #[error("run directory {path}: {detail}")]
    Output {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
}

/// The `deadline` section of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeadlineSection {
    /// The deadline, ns.
    pub deadline_ns: u64,
    /// Cycles whose `response` or `actuation` exceeded it.
    pub misses: u64,
    /// … of which by `response` (controller).
    pub response_misses: u64,
    /// … of which by `actuation` (valve driver).
    pub actuation_misses: u64,
    /// Releases never run.
    pub skipped_periods: u64,
    /// Cycles that missed, by cycle number.
    pub miss_events: Vec<crate::latency::Outlier>,
    /// Cycles after which releases were skipped.
    pub skip_events: Vec<crate::latency::Outlier>,
}

/// The `faults` section of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSection {
    /// Cycles that reused the previous state (no new one had arrived).
    pub stale_states: u64,
    /// Cycles held (u = 0) for lack of a fresh state.
    pub held_cycles: u64,
    /// Commands the valve driver rejected (non-finite).
    pub rejected_commands: u64,
    /// Samples missing from the recording, per topic.
    pub lost_samples: BTreeMap<String, u64>,
    /// Samples recorded, per topic.
    pub recorded_samples: BTreeMap<String, u64>,
    /// Lockstep: valve samples that did not match the plant's step.
    pub out_of_step: u64,
}

/// The `platform` section of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlatformSection {
    /// The host.
    pub host: HostInfo,
    /// What each process obtained (policy, priority, core, mlock).
    pub processes: BTreeMap<String, RtReport>,
    /// Allocator activity in the controller's loop.
    pub loop_allocations: Option<crate::rt_alloc::RtAllocStats>,
}

/// Where and how to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run directory.
    pub out: PathBuf,
    /// Directory holding the `fin-*` binaries (normally the one of `finstack` itself).
    pub bin_dir: PathBuf,
    /// Show progress while running.
    pub progress: bool,
}

struct Proc {
    name: &'static str,
    child: Child,
}

fn output_err(path: &Path, e: impl std::fmt::Display) -> RunError {
    RunError::Output { path: path.to_path_buf(), detail: e.to_string() }
}

fn spawn(
    name: &'static str,
    opts: &RunOptions,
    config_path: &Path,
) -> Result<(Proc, mpsc::Receiver<String>), RunError> {
    let path = opts.bin_dir.join(name);
    let mut cmd = Command::new(&path);
    cmd.arg("--config").arg(config_path).arg("--out").arg(&opts.out).stdout(Stdio::piped()).stdin(Stdio::null());
    // SAFETY: prctl is async-signal-safe; the child gets SIGTERM if the launcher dies.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            // Own process group: a terminal's Ctrl-C reaches only the launcher, which then
            // stops the children in order.
            libc::setpgid(0, 0);
            Ok(())
        });
    }
    let mut child =
        cmd.spawn().map_err(|source| RunError::Spawn { process: name.into(), path: path.clone(), source })?;
    let stdout = child.stdout.take().expect("piped");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    Ok((Proc { name, child }, rx))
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

fn signal(p: &Proc, sig: libc::c_int) {
    // SAFETY: plain kill(2) on our own child.
    unsafe { libc::kill(p.child.id() as libc::pid_t, sig) };
}

fn stop(p: &mut Proc) -> Option<ExitStatus> {
    if let Ok(Some(s)) = p.child.try_wait() {
        return Some(s);
    }
    signal(p, libc::SIGTERM);
    let end = Instant::now() + STOP_TIMEOUT;
    while Instant::now() < end {
        if let Ok(Some(s)) = p.child.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    eprintln!("finstack: {} did not stop within {STOP_TIMEOUT:?}; killing it", p.name);
    let _ = p.child.kill();
    p.child.wait().ok()
}

/// Stops the started processes in shutdown order: controller, valve, plant, logger.
fn stop_all(procs: &mut [Proc]) {
    for name in ["fin-controller", "fin-valve", "fin-plant", "fin-logger"] {
        if let Some(p) = procs.iter_mut().find(|p| p.name == name) {
            stop(p);
        }
    }
}

/// Runs the stack for `cfg` (already validated) and writes the run directory. Returns the
/// summary.
pub fn run_stack(cfg: &Config, opts: &RunOptions) -> Result<RunSummary, RunError> {
    std::fs::create_dir_all(&opts.out).map_err(|e| output_err(&opts.out, e))?;
    let config_path = opts.out.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml_string()).map_err(|e| output_err(&config_path, e))?;
    for stale in ["controller.json", "valve.json", "logger.json"] {
        let _ = std::fs::remove_file(opts.out.join(stale));
    }
    let mut procs: Vec<Proc> = Vec::new();
    let started = start_all(opts, &config_path, &mut procs);
    let outcome = started.and_then(|()| supervise(cfg, opts, &mut procs));
    stop_all(&mut procs);
    if let Err(e) = crate::ipc::remove_unused_domain(&cfg.ipc.prefix) {
        eprintln!("finstack: warning: iceoryx2 clean-up of prefix {:?}: {e}", cfg.ipc.prefix);
    }
    outcome?;
    let summary = merge_results(cfg, &opts.out)?;
    summary.write(&opts.out.join("summary.json")).map_err(|e| output_err(&opts.out.join("summary.json"), e))?;
    Ok(summary)
}

fn start_all(opts: &RunOptions, config_path: &Path, procs: &mut Vec<Proc>) -> Result<(), RunError> {
    for name in PROCESSES {
        let (mut p, lines) = spawn(name, opts, config_path)?;
        let ready = wait_ready(&mut p, &lines);
        procs.push(p);
        ready?;
        // keep draining its stdout so that the child never blocks on a full pipe
        std::thread::spawn(move || for _ in lines {});
    }
    Ok(())
}

fn supervise(cfg: &Config, opts: &RunOptions, procs: &mut [Proc]) -> Result<(), RunError> {
    let start = Instant::now();
    let duration = Duration::from_secs_f64(cfg.loop_.duration_s + cfg.loop_.period_s);
    let tty = std::io::stderr().is_terminal();
    let mut last_print = Instant::now();
    loop {
        if termination_requested() {
            eprintln!("finstack: stop requested; stopping the stack");
            return Ok(());
        }
        for p in procs.iter_mut() {
            if let Ok(Some(status)) = p.child.try_wait() {
                if p.name == "fin-controller" && status.success() {
                    if opts.progress && tty {
                        eprintln!();
                    }
                    return Ok(());
                }
                return Err(RunError::UnexpectedExit { process: p.name.into(), status: status.to_string() });
            }
        }
        if opts.progress && last_print.elapsed() >= Duration::from_millis(if tty { 200 } else { 5000 }) {
            last_print = Instant::now();
            let frac = (start.elapsed().as_secs_f64() / duration.as_secs_f64()).min(1.0);
            if tty {
                let bar = "#".repeat((frac * 40.0) as usize);
                eprint!("\r[{bar:<40}] {:>5.1} % of {:.1} s", frac * 100.0, cfg.loop_.duration_s);
                let _ = std::io::stderr().flush();
            } else {
                eprintln!("finstack: running, {:.0} % of {:.1} s", frac * 100.0, cfg.loop_.duration_s);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, RunError> {
    let text = std::fs::read_to_string(path).map_err(|e| output_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| output_err(path, e))
}

fn to_value<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("serialises")
}

/// Builds `summary.json` from what the processes left in `dir`.
pub fn merge_results(cfg: &Config, dir: &Path) -> Result<RunSummary, RunError> {
    let controller: ControllerReport = read_json(&dir.join("controller.json"))?;
    let valve: ValveReport = read_json(&dir.join("valve.json"))?;
    let logger: LoggerReport = read_json(&dir.join("logger.json"))?;
    let plant_path = dir.join(format!("plant-{}.json", cfg.plant.source_id));
    let plant: Option<PlantReport> = read_json(&plant_path).ok();
    let traj_path = dir.join("trajectory.csv");
    let file = std::fs::File::open(&traj_path).map_err(|e| output_err(&traj_path, e))?;
    let rows = read_trajectory(BufReader::new(file)).map_err(|e| output_err(&traj_path, e))?;
    let tracking = TrackingFigures::compute(&rows, &Reference::new(&cfg.reference).steps());

    let mut latency: BTreeMap<String, LatencyFigures> = controller.latency_ns.clone();
    latency.extend(valve.latency_ns.clone());
    let deadline = DeadlineSection {
        deadline_ns: controller.deadline_ns,
        misses: controller.counters.misses + valve.counters.misses,
        response_misses: controller.counters.misses,
        actuation_misses: valve.counters.misses,
        skipped_periods: controller.counters.skipped_periods,
        miss_events: controller.miss_events.clone(),
        skip_events: controller.skip_events.clone(),
    };
    let topics = ["state", "command", "valve", "telemetry"];
    let faults = FaultSection {
        stale_states: controller.counters.stale_states,
        held_cycles: controller.counters.held_cycles,
        rejected_commands: valve.counters.rejected,
        lost_samples: topics.iter().map(|t| (t.to_string(), logger.lost(t))).collect(),
        recorded_samples: topics.iter().map(|t| (t.to_string(), logger.recorded(t))).collect(),
        out_of_step: plant.as_ref().map_or(0, |p| p.counters.out_of_step),
    };
    let mut processes = BTreeMap::new();
    processes.insert("fin-controller".to_string(), controller.rt.clone());
    processes.insert("fin-valve".to_string(), valve.rt.clone());
    if let Some(p) = &plant {
        processes.insert("fin-plant".to_string(), p.rt.clone());
    }
    if let Some(rt) = &logger.rt {
        processes.insert("fin-logger".to_string(), rt.clone());
    }
    let platform =
        PlatformSection { host: HostInfo::current(), processes, loop_allocations: controller.loop_allocations };
    let mut sections = serde_json::Map::new();
    sections.insert("latency_ns".into(), to_value(&latency));
    sections.insert("deadline".into(), to_value(&deadline));
    sections.insert("faults".into(), to_value(&faults));
    sections.insert("platform".into(), to_value(&platform));
    Ok(RunSummary { name: cfg.name.clone(), kind: "run".into(), cycles: rows.len() as u64, tracking, sections })
}

/// The table `finstack run` prints.
pub fn summary_table(summary: &RunSummary) -> String {
    let get = |k: &str| summary.sections.get(k).cloned().unwrap_or_default();
    let latency: BTreeMap<String, LatencyFigures> = serde_json::from_value(get("latency_ns")).unwrap_or_default();
    let mut s = summary.tracking_text();
    s +=
        &format!("{:<12} {:>8} {:>10} {:>10} {:>10} {:>10}   (µs)\n", "measure", "count", "p50", "p99", "p99.9", "max");
    for name in ["wake", "compute", "response", "actuation", "state_age"] {
        if let Some(f) = latency.get(name) {
            let us = |v: u64| v as f64 / 1000.0;
            s += &format!(
                "{:<12} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1}\n",
                name,
                f.count,
                us(f.p50),
                us(f.p99),
                us(f.p999),
                us(f.max)
            );
        }
    }
    if let Ok(d) = serde_json::from_value::<DeadlineSection>(get("deadline")) {
        s += &format!(
            "deadline {:.3} ms: {} misses (response {}, actuation {}), {} skipped periods\n",
            d.deadline_ns as f64 / 1e6,
            d.misses,
            d.response_misses,
            d.actuation_misses,
            d.skipped_periods
        );
    }
    if let Ok(f) = serde_json::from_value::<FaultSection>(get("faults")) {
        let lost: u64 = f.lost_samples.values().sum();
        s += &format!(
            "faults: {} stale states, {} held cycles, {} rejected commands, {} lost samples\n",
            f.stale_states, f.held_cycles, f.rejected_commands, lost
        );
    }
    if let Ok(p) = serde_json::from_value::<PlatformSection>(get("platform")) {
        s += &format!("host: {}\n", p.host.one_line());
        for (name, rt) in &p.processes {
            let core = rt.core.map_or("unpinned".to_string(), |c| format!("core {c}"));
            s += &format!(
                "  {name:<15} {} {} {core}, mlockall {}{}\n",
                rt.policy,
                rt.priority,
                if rt.mlockall { "yes" } else { "NO" },
                if rt.warnings.is_empty() {
                    String::new()
                } else {
                    format!(" — WARNING: {}", rt.warnings.join("; "))
                }
            );
        }
        if let Some(a) = p.loop_allocations {
            s += &format!(
                "controller loop: {} system-allocator calls; {} iceoryx2 per-sample blocks from the fixed pool (high-water {})\n",
                a.rt_system_allocations, a.pool_allocations, a.pool_high_water
            );
        }
    }
    s
}
