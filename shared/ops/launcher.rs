//! `finstack run`: starts the four processes of one fin from one config, supervises them and
//! stops them; [`crate::ops::merge`] then turns what they measured into `summary.json`
//! (DESIGN.md §2, §6).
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

use crate::config::Config;
use crate::data::summary::RunSummary;
use crate::ops::faults::{Fault, FaultAction, FaultEvent};
use crate::rt::termination_requested;
use crate::stack::claim::FinClaim;
use crate::stack::process::{Role, READY_PREFIX, REPORT_PREFIX};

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
    let printed = PRINTED_REPORTS.lock().unwrap_or_else(|e| e.into_inner()).clone();
    let mut summary = crate::ops::merge::merge_results(cfg, &opts.out, &events, &printed)?;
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
