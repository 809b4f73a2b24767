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
use std::os::fd::RawFd;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::data::summary::RunSummary;
use crate::data::trajectory::read_trajectory;
use crate::model::metrics::TrackingFigures;
use crate::model::reference::Reference;
use crate::ops::faults::{Fault, FaultAction, FaultEvent};
use crate::rt::latency::LatencyFigures;
use crate::rt::platform::HostInfo;
use crate::rt::{termination_requested, RtReport};
use crate::stack::claim::FinClaim;
use crate::stack::controller::ControllerReport;
use crate::stack::logger::LoggerReport;
use crate::stack::plant::PlantReport;
use crate::stack::process::{Role, READY_PREFIX, REPORT_PREFIX};
use crate::stack::valve_driver::ValveReport;

/// How long a process may take to print `READY`.
pub const READY_TIMEOUT: Duration = Duration::from_secs(15);
/// How long a process may take to exit after SIGTERM before it is killed.
pub const STOP_TIMEOUT: Duration = Duration::from_secs(5);

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Another stack owns the fin (or its claim file is unusable): nothing was started.
    #[error(transparent)]
    Claim(#[from] crate::stack::claim::ClaimError),
    /// `[rt] require_rt = true` and the machine will refuse part of the real-time set-up:
    /// nothing was started.
    #[error("rt.require_rt = true, but {0}")]
    RtRequired(String),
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
    /// Cycles whose `response` missed, by cycle number.
    pub miss_events: Vec<crate::rt::latency::Outlier>,
    /// Cycles whose `actuation` missed, by cycle number.
    pub actuation_miss_events: Vec<crate::rt::latency::Outlier>,
    /// Cycles after which releases were skipped.
    pub skip_events: Vec<crate::rt::latency::Outlier>,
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
    /// Commands the valve driver dropped, by reason: `non_finite`, and `foreign_publisher`
    /// (published on the fin's command topic by anything but its controller).
    pub rejected_commands_by_reason: BTreeMap<String, u64>,
    /// `finstack swap` requests the controller refused (unknown or stale source).
    pub refused_swaps: u64,
    /// Receive errors the controller counted on `control` and `valve` (the loop went on).
    pub receive_errors: u64,
    /// State samples the controller rejected, by reason.
    pub rejected_states: crate::stack::controller::RejectedStates,
    /// Cycles without valve acknowledgement.
    pub missing_actuation_cycles: u64,
    /// Times the valve watchdog vented.
    pub watchdog_trips: u64,
    /// Switches of the followed state source.
    pub source_switches: u64,
    /// Logger segments (1 + logger restarts).
    pub logger_segments: u32,
    /// Where the recording has holes, and how many samples each lost.
    pub recording_gaps: Vec<RecordingGap>,
    /// Faults injected by `--fault`, with the reaction observed.
    pub injected: Vec<crate::ops::faults::FaultReaction>,
    /// Samples missing from the recording, per topic.
    pub lost_samples: BTreeMap<String, u64>,
    /// Samples recorded, per topic.
    pub recorded_samples: BTreeMap<String, u64>,
    /// Lockstep: valve samples that did not match the plant's step.
    pub out_of_step: u64,
    /// Samples the last logger received but could not write (e.g. a full disk), per topic;
    /// included in `lost_samples`.
    #[serde(default)]
    pub unwritten_samples: BTreeMap<String, u64>,
    /// Why the recording or the run directory is incomplete (a full disk, say), one line per
    /// file; empty when everything was written.
    #[serde(default)]
    pub recording_errors: Vec<String>,
}

/// The `platform` section of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlatformSection {
    /// The host.
    pub host: HostInfo,
    /// What each process obtained (policy, priority, core, mlock).
    pub processes: BTreeMap<String, RtReport>,
    /// Allocator activity in the controller's loop.
    pub loop_allocations: Option<crate::rt::alloc::RtAllocStats>,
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
}

struct Proc {
    name: &'static str,
    child: Child,
    /// Killed or stopped by the fault plan: its exit is expected.
    planned_exit: bool,
}

fn output_err(path: &Path, e: impl std::fmt::Display) -> RunError {
    RunError::Output { path: path.to_path_buf(), detail: e.to_string() }
}

fn spawn(
    role: Role,
    opts: &RunOptions,
    config_path: &Path,
    claim: RawFd,
) -> Result<(Proc, mpsc::Receiver<String>), RunError> {
    let name = role.process_name();
    let mut cmd = Command::new(&opts.exe);
    cmd.arg("service").arg(role.word());
    cmd.arg("--config").arg(config_path).arg("--out").arg(&opts.out).stdout(Stdio::piped()).stdin(Stdio::null());
    cmd.env(crate::stack::claim::CLAIM_FD_ENV, claim.to_string());
    // SAFETY: prctl, setpgid and fcntl are async-signal-safe.
    unsafe {
        cmd.pre_exec(move || {
            // The child gets SIGTERM if the launcher dies.
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            // Own process group: a terminal's Ctrl-C reaches only the launcher, which then
            // stops the children in order.
            libc::setpgid(0, 0);
            // The fin's claim lives on in every process of the stack.
            crate::stack::claim::FinClaim::keep_open_in_child(claim)
        });
    }
    let path = opts.exe.clone();
    let mut child = cmd.spawn().map_err(|source| RunError::Spawn { process: name.into(), path, source })?;
    let stdout = child.stdout.take().expect("piped");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    Ok((Proc { name, child, planned_exit: false }, rx))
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
        for p in procs.iter_mut().filter(|p| p.name == name) {
            stop(p);
        }
    }
}

/// Runs the stack for `cfg` (already validated) and writes the run directory. Returns the
/// summary.
pub fn run_stack(cfg: &Config, opts: &RunOptions) -> Result<RunSummary, RunError> {
    PRINTED_REPORTS.lock().unwrap_or_else(|e| e.into_inner()).clear();
    // Claim the fin before anything touches its topics or the run directory: a second stack
    // on the same prefix and fin stops here.
    let claim = FinClaim::acquire(&cfg.ipc.prefix, cfg.fin.id, "finstack run")?;
    let refused = crate::rt::preflight(cfg.rt.controller_priority, &[cfg.rt.controller_core, cfg.rt.io_core]);
    if cfg.rt.require_rt && !refused.is_empty() {
        return Err(RunError::RtRequired(crate::rt::join_warnings(&refused)));
    }
    for w in &refused {
        eprintln!("finstack: WARNING: {w} — the stack runs, but its latency figures are not real-time figures");
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| output_err(&opts.out, e))?;
    let config_path = opts.out.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml_string()).map_err(|e| output_err(&config_path, e))?;
    remove_previous_results(&opts.out);
    let mut procs: Vec<Proc> = Vec::new();
    let started = start_all(opts, &config_path, claim.raw_fd(), &mut procs);
    let outcome = started.and_then(|()| supervise(cfg, opts, &config_path, claim.raw_fd(), &mut procs));
    stop_all(&mut procs);
    // iceoryx2's per-prefix management segment goes only if finstack created it: with the
    // default prefix it may be shared with every other iceoryx2 application on the host.
    if let Err(e) = crate::wire::ipc::clean_up_domain(&cfg.ipc.prefix) {
        eprintln!("finstack: warning: iceoryx2 clean-up of prefix {:?}: {e}", cfg.ipc.prefix);
    }
    drop(claim);
    let events = outcome?;
    let mut summary = merge_results(cfg, &opts.out, &events)?;
    let path = opts.out.join("summary.json");
    if let Err(e) = summary.write(&path) {
        // The disk is full, say: the summary still reaches the caller (and stdout), and says
        // that it is not in the run directory.
        let _ = std::fs::remove_file(&path);
        if let Some(errors) = summary.sections.get_mut("faults").and_then(|f| f.get_mut("recording_errors")) {
            if let Some(list) = errors.as_array_mut() {
                list.push(serde_json::Value::String(format!("{}: {e}", path.display())));
            }
        }
    }
    Ok(summary)
}

/// Removes what an earlier run left in `dir`, so that nothing stale is merged.
fn remove_previous_results(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let stale = ["controller", "valve", "plant-", "logger", "recording", "trajectory", "summary", "run-clock"]
            .iter()
            .any(|p| name.starts_with(p))
            || name.ends_with(".hgrm")
            || name.ends_with(".hist")
            || name.ends_with(".hlog");
        if stale && e.path().is_file() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Reports the processes printed instead of writing them (`REPORT <name> <json>`: the run
/// directory was full), by file name.
static PRINTED_REPORTS: std::sync::Mutex<BTreeMap<String, String>> = std::sync::Mutex::new(BTreeMap::new());

fn printed_report(name: &str) -> Option<String> {
    PRINTED_REPORTS.lock().unwrap_or_else(|e| e.into_inner()).get(name).cloned()
}

/// Whether a process that just exited printed its report `name` (its stdout is read by
/// another thread, which may still be at it: allow it a moment).
fn await_printed_report(name: &str) -> bool {
    let end = Instant::now() + Duration::from_millis(500);
    while printed_report(name).is_none() {
        if Instant::now() > end {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    true
}

fn start_one(role: Role, opts: &RunOptions, config_path: &Path, claim: RawFd) -> Result<Proc, RunError> {
    let (mut p, lines) = spawn(role, opts, config_path, claim)?;
    let ready = wait_ready(&mut p, &lines);
    // keep draining its stdout so that the child never blocks on a full pipe, and keep a
    // report it prints because the run directory would not take it
    std::thread::spawn(move || {
        for line in lines {
            if let Some((name, json)) = line.strip_prefix(REPORT_PREFIX).and_then(|r| r.trim_start().split_once(' ')) {
                PRINTED_REPORTS.lock().unwrap_or_else(|e| e.into_inner()).insert(name.to_string(), json.to_string());
            }
        }
    });
    match ready {
        Ok(()) => Ok(p),
        Err(e) => {
            let _ = p.child.kill();
            let _ = p.child.wait();
            Err(e)
        }
    }
}

fn start_all(opts: &RunOptions, config_path: &Path, claim: RawFd, procs: &mut Vec<Proc>) -> Result<(), RunError> {
    for role in Role::START_ORDER {
        procs.push(start_one(role, opts, config_path, claim)?);
    }
    Ok(())
}

/// Carries out one fault-plan step.
fn inject(
    fault: &Fault,
    opts: &RunOptions,
    config_path: &Path,
    claim: RawFd,
    procs: &mut Vec<Proc>,
) -> Result<FaultEvent, RunError> {
    let at_ns = crate::rt::now_ns();
    let current = procs.iter_mut().rev().find(|p| p.name == fault.process && !p.planned_exit);
    let pid = match fault.action {
        FaultAction::Kill | FaultAction::Term => {
            if let Some(p) = current {
                p.planned_exit = true;
                signal(p, if fault.action == FaultAction::Kill { libc::SIGKILL } else { libc::SIGTERM });
            }
            None
        }
        FaultAction::Restart => {
            let role = Role::from_process_name(fault.process).expect("fault plans name stack processes");
            let p = start_one(role, opts, config_path, claim)?;
            let pid = p.child.id();
            procs.push(p);
            Some(pid)
        }
    };
    eprintln!("finstack: fault {fault} carried out");
    Ok(FaultEvent { fault: fault.to_string(), at_ns, pid })
}

fn supervise(
    cfg: &Config,
    opts: &RunOptions,
    config_path: &Path,
    claim: RawFd,
    procs: &mut Vec<Proc>,
) -> Result<Vec<FaultEvent>, RunError> {
    let start = Instant::now();
    let duration = Duration::from_secs_f64(cfg.loop_.duration_s + cfg.loop_.period_s);
    let tty = std::io::stderr().is_terminal();
    let mut last_print = Instant::now();
    let mut plan: Vec<Fault> = opts.faults.clone();
    plan.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    let mut plan = plan.into_iter().peekable();
    let mut events = Vec::new();
    loop {
        if termination_requested() {
            eprintln!("finstack: stop requested; stopping the stack");
            return Ok(events);
        }
        while let Some(f) = plan.next_if(|f| start.elapsed().as_secs_f64() >= f.at_s) {
            events.push(inject(&f, opts, config_path, claim, procs)?);
        }
        let mut finished = false;
        let mut failed = None;
        for p in procs.iter_mut() {
            if let Ok(Some(status)) = p.child.try_wait() {
                if p.planned_exit {
                    continue;
                }
                // A controller that ran to the end but could not write its results printed
                // its report instead: the run is over, its summary says what is missing.
                if p.name == "fin-controller"
                    && (status.success()
                        || opts.out.join("controller.json").is_file()
                        || await_printed_report("controller.json"))
                {
                    finished = true;
                } else if p.name == "fin-logger" {
                    // The recording failed (its own stderr line says why); the fin stays
                    // controlled to the end of the run. The summary lists the loss.
                    eprintln!("finstack: fin-logger exited ({status}); the stack runs on without a recording");
                    p.planned_exit = true;
                } else if opts.keep_going && p.name != "fin-controller" {
                    eprintln!("finstack: {} exited ({status}); keeping the stack running (--keep-going)", p.name);
                    p.planned_exit = true;
                } else {
                    failed = Some(RunError::UnexpectedExit { process: p.name.into(), status: status.to_string() });
                }
            }
        }
        if let Some(e) = failed {
            return Err(e);
        }
        let controller_alive =
            procs.iter_mut().any(|p| p.name == "fin-controller" && matches!(p.child.try_wait(), Ok(None)));
        // Done when the controller finished, or when it is gone for good (killed by the plan
        // with no step left that could bring it back).
        if !controller_alive && (finished || plan.peek().is_none()) {
            if opts.progress && tty {
                eprintln!();
            }
            return Ok(events);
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
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, RunError> {
    let text = std::fs::read_to_string(path).map_err(|e| output_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| output_err(path, e))
}

/// A process's report: its file in `dir`, or else the copy it printed because the file could
/// not be written (noted in `missing`).
fn read_report<T: serde::de::DeserializeOwned>(
    dir: &Path,
    name: &str,
    missing: &mut Vec<String>,
) -> Result<T, RunError> {
    let path = dir.join(name);
    match read_json(&path) {
        Ok(v) => Ok(v),
        Err(e) => match printed_report(name) {
            Some(text) => {
                missing.push(format!("{}: not written (the process printed it on stdout instead)", path.display()));
                serde_json::from_str(&text).map_err(|e| output_err(&path, e))
            }
            None => Err(e),
        },
    }
}

fn to_value<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("serialises")
}

/// A gap in the recording between two logger segments.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecordingGap {
    /// Topic.
    pub topic: String,
    /// Producer.
    pub source_id: u32,
    /// First missing sequence number.
    pub from_seq: u64,
    /// Samples missing.
    pub lost: u64,
    /// Last recorded sample before the gap, CLOCK_MONOTONIC ns.
    pub after_ns: u64,
    /// First recorded sample after the gap, ns.
    pub before_ns: u64,
}

/// The logger segments of a run, merged.
struct MergedSegments {
    /// The segments' reports, in order.
    segments: Vec<LoggerReport>,
    /// topic → (recorded, lost).
    per_topic: BTreeMap<String, (u64, u64)>,
    /// The holes between segments.
    gaps: Vec<RecordingGap>,
}

/// Merges the logger segments of a run: recorded and lost samples per topic, and the gaps.
fn merge_logger_segments(dir: &Path) -> Result<MergedSegments, RunError> {
    // A logger killed in the middle of a checkpoint leaves a segment cut short, and no
    // restarted logger may have come to repair it: repair every one before reading.
    for path in crate::stack::logger::recording_segments(dir) {
        if let Err(e) = crate::stack::logger::repair_segment(&path) {
            eprintln!("finstack: warning: cannot repair {}: {e}", path.display());
        }
    }
    let mut segments = Vec::new();
    for n in 0.. {
        let path = dir.join(crate::stack::logger::segment_file("logger", "json", n));
        if !path.exists() {
            break;
        }
        segments.push(read_json::<LoggerReport>(&path)?);
    }
    if segments.is_empty() {
        return Err(output_err(&dir.join("logger.json"), "no logger report (the logger never stopped cleanly)"));
    }
    let mut per_topic: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let mut gaps = Vec::new();
    for topic in ["state", "command", "valve", "telemetry", "control"] {
        // One producer instance (publisher) may span several logger segments.
        let mut by_publisher: BTreeMap<String, Vec<crate::stack::logger::SourceCounts>> = BTreeMap::new();
        for seg in &segments {
            for c in seg.topics.get(topic).into_iter().flatten() {
                by_publisher.entry(c.publisher.clone()).or_default().push(c.clone());
            }
        }
        let (mut recorded, mut lost) = (0, 0);
        for (_, mut parts) in by_publisher {
            parts.sort_by_key(|c| c.first_stamp_ns);
            for (i, c) in parts.iter().enumerate() {
                recorded += c.recorded;
                lost += c.lost;
                let Some(prev) = i.checked_sub(1).map(|j| &parts[j]) else { continue };
                if c.first_seq > prev.last_seq + 1 {
                    let n = c.first_seq - prev.last_seq - 1;
                    lost += n;
                    gaps.push(RecordingGap {
                        topic: topic.into(),
                        source_id: c.source_id,
                        from_seq: prev.last_seq + 1,
                        lost: n,
                        after_ns: prev.last_stamp_ns,
                        before_ns: c.first_stamp_ns,
                    });
                } else if c.first_seq <= prev.last_seq {
                    // history re-delivered to the new segment: recorded twice
                    recorded -= (prev.last_seq - c.first_seq + 1).min(c.recorded);
                }
            }
        }
        // What the last logger received but could not write (a full disk) is lost too. An
        // earlier segment's unwritten samples already lie in the gap to the next segment.
        lost += segments.last().and_then(|seg| seg.unwritten.get(topic)).copied().unwrap_or(0);
        if recorded > 0 || lost > 0 {
            per_topic.insert(topic.to_string(), (recorded, lost));
        }
    }
    Ok(MergedSegments { segments, per_topic, gaps })
}

/// The trajectory rows of all logger segments, one per cycle, in k order.
fn merged_trajectory(
    dir: &Path,
    segments: &[LoggerReport],
) -> Result<Vec<crate::data::trajectory::TrajectoryRow>, RunError> {
    let mut rows = Vec::new();
    for seg in segments {
        let path = dir.join(&seg.trajectory);
        let file = std::fs::File::open(&path).map_err(|e| output_err(&path, e))?;
        rows.extend(read_trajectory(BufReader::new(file)).map_err(|e| output_err(&path, e))?);
    }
    rows.sort_by_key(|r| r.k);
    rows.dedup_by_key(|r| r.k);
    Ok(rows)
}

/// The cycles the controller held (HOLD flag in its telemetry), from every recording
/// segment: they had no fresh measurement.
fn held_cycles(dir: &Path) -> std::collections::BTreeSet<u64> {
    let hold = u64::from(crate::wire::samples::command_flags::HOLD);
    crate::stack::logger::read_run_recording(dir)
        .into_iter()
        .filter(|m| m.topic == "telemetry" && m.u64("flags") & hold != 0)
        .map(|m| m.u64("k"))
        .collect()
}

/// Builds `summary.json` from what the processes left in `dir`; `events` are the faults the
/// plan injected.
pub fn merge_results(cfg: &Config, dir: &Path, events: &[FaultEvent]) -> Result<RunSummary, RunError> {
    let mut missing = Vec::new();
    let controller: ControllerReport = read_report(dir, "controller.json", &mut missing)?;
    let valve: ValveReport = read_report(dir, "valve.json", &mut missing)?;
    let MergedSegments { segments, per_topic, gaps } = merge_logger_segments(dir)?;
    let plant_path = dir.join(format!("plant-{}.json", cfg.plant.source_id));
    let plant: Option<PlantReport> = read_json(&plant_path).ok();
    let rows = merged_trajectory(dir, &segments)?;
    let held = held_cycles(dir);
    let tracking =
        TrackingFigures::compute_measured(&rows, &Reference::new(&cfg.reference).steps(), |r| !held.contains(&r.k));

    let mut latency: BTreeMap<String, LatencyFigures> = controller.latency_ns.clone();
    latency.extend(valve.latency_ns.clone());
    let deadline = DeadlineSection {
        deadline_ns: controller.deadline_ns,
        misses: controller.counters.misses + valve.counters.misses,
        response_misses: controller.counters.misses,
        actuation_misses: valve.counters.misses,
        skipped_periods: controller.counters.skipped_periods,
        miss_events: controller.miss_events.clone(),
        actuation_miss_events: valve.miss_events.clone(),
        skip_events: controller.skip_events.clone(),
    };
    let lost_samples: BTreeMap<String, u64> = per_topic.iter().map(|(t, (_, l))| (t.clone(), *l)).collect();
    let faults = FaultSection {
        stale_states: controller.counters.stale_states,
        held_cycles: controller.counters.held_cycles,
        rejected_commands: valve.counters.rejected,
        rejected_commands_by_reason: BTreeMap::from([
            ("non_finite".to_string(), valve.counters.rejected),
            ("foreign_publisher".to_string(), valve.counters.foreign_publisher),
        ]),
        refused_swaps: controller.counters.refused_controls,
        receive_errors: controller.counters.receive_errors,
        rejected_states: controller.counters.rejected_states,
        missing_actuation_cycles: controller.counters.missing_actuation_cycles,
        watchdog_trips: valve.counters.watchdog_trips,
        source_switches: controller.counters.source_switches,
        recorded_samples: per_topic.iter().map(|(t, (r, _))| (t.clone(), *r)).collect(),
        injected: crate::ops::faults::analyse(events, dir, &lost_samples),
        lost_samples,
        recording_gaps: gaps,
        logger_segments: segments.len() as u32,
        unwritten_samples: segments.last().map(|seg| seg.unwritten.clone()).unwrap_or_default(),
        recording_errors: segments
            .iter()
            .flat_map(|seg| seg.write_errors.iter().map(|e| dir.join(e).display().to_string()))
            .chain(missing)
            .collect(),
        out_of_step: plant.as_ref().map_or(0, |p| p.counters.out_of_step),
    };
    let mut processes = BTreeMap::new();
    processes.insert("fin-controller".to_string(), controller.rt.clone());
    processes.insert("fin-valve".to_string(), valve.rt.clone());
    if let Some(p) = &plant {
        processes.insert("fin-plant".to_string(), p.rt.clone());
    }
    if let Some(rt) = segments.last().and_then(|l| l.rt.as_ref()) {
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
        for (what, events) in [("response", &d.miss_events), ("actuation", &d.actuation_miss_events)] {
            if !events.is_empty() {
                let listed: Vec<String> =
                    events.iter().take(10).map(|o| format!("k={} {:.2} ms", o.k, o.value_ns as f64 / 1e6)).collect();
                s += &format!("  {what} misses: {}{}\n", listed.join(", "), if events.len() > 10 { ", …" } else { "" });
            }
        }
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
