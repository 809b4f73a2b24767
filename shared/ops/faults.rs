//! Fault rehearsal for `finstack run --fault …`: a plan of process kills and restarts, and of
//! stalls whose cause is known, at given times; after the run, the reaction each one caused,
//! measured from the recording.
//!
//! ```
//! use finstack_ops::faults::{Fault, FaultAction};
//! let f: Fault = "kill:plant@2.5".parse().unwrap();
//! assert_eq!((f.action, f.process, f.at_s), (FaultAction::Kill, "fin-plant", 2.5));
//! let hog: Fault = "hog:core1@2+50ms".parse().unwrap();
//! assert_eq!((hog.action, hog.core, hog.duration_ms), (FaultAction::Hog, Some(1), 50.0));
//! assert_eq!(hog.to_string(), "hog:core1@2+50ms");
//! let one: Fault = "kill:plant/3@2".parse().unwrap();
//! assert_eq!((one.process, one.fin), ("fin-plant", Some(3)));
//! assert_eq!(one.to_string(), "kill:plant/3@2");
//! let hw: Fault = "unplug:hardware/11@3".parse().unwrap();
//! assert_eq!((hw.action, hw.process, hw.fin), (FaultAction::Unplug, "fin-hw", Some(11)));
//! assert_eq!(hw.to_string(), "unplug:hardware/11@3");
//! ```
//!
//! In a several-fin run (`--fins N`) each fin has a plant emulator of its own:
//! `kill:plant/3@2` kills fin 3's, and its reaction is read from fin 3's telemetry; a plan
//! step without `/<fin>` acts on every fin's. The hardware driver runs once per device:
//! `unplug:hardware/3@2` (and `kill`, `term`, `restart`, `replug` of `hardware/3`) acts on the
//! `fin-hw` of fin 3's device — every fin that device serves — and its reaction is read from
//! fin 3's telemetry.
//!
//! The two stalls are the ground truth of the deadline proof ([`finstack_data::attribution`]):
//! - `hog:core<N>@<s>+<ms>ms`: a SCHED_FIFO spinner at the sentinels' priority takes core N
//!   for that long — the platform's (the sentinel of core N is held off as long);
//! - `stall:controller@<s>+<ms>ms`: the controller burns that long inside one cycle while its
//!   core is free — the stack's own (the sentinel, above it, wakes on time).
//!
//! Reactions (DESIGN.md §2, the fault-tolerance issue):
//! - plant killed → the controller holds: time and cycles from the kill to the first HOLD cycle;
//! - plant restarted → control resumes: time to the first cycle without HOLD;
//! - valve driver killed → the controller flags NO_ACTUATION: time to the first flagged cycle;
//! - valve driver restarted → time to its first applied command;
//! - controller killed → the valve driver vents: time to its first WATCHDOG_VENTED sample;
//! - controller restarted → time to its first command;
//! - hardware driver killed, or its device unplugged → the controller holds;
//! - hardware driver restarted, or its device plugged back in → control resumes;
//! - logger killed/restarted → the samples missing between the recording's segments.

use finstack_data::attribution::{ByCause, MissEvent};
use finstack_data::summary::{DeadlineSection, FaultReaction};
use std::collections::BTreeMap;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use finstack_config::Config;
use finstack_data::recording::RecordedMessage;
use finstack_wire::samples::{command_flags, valve_flags};

/// What happens to the process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultAction {
    /// SIGKILL: a crash.
    Kill,
    /// SIGTERM: an orderly stop.
    Term,
    /// Start the process again (after a kill or stop).
    Restart,
    /// Take a core with a SCHED_FIFO spinner for `duration_ms`.
    Hog,
    /// Make the controller burn `duration_ms` inside one cycle.
    Stall,
    /// Hardware driver only: drop the link to the device and keep it down (SIGUSR1), as a
    /// pulled cable would.
    Unplug,
    /// Hardware driver only: let it reconnect (SIGUSR2).
    Replug,
}

/// One step of a fault plan: `<kill|term|restart>:<plant|valve|controller|logger>@<seconds>`,
/// `hog:core<N>@<seconds>+<ms>ms` or `stall:controller@<seconds>+<ms>ms`, seconds after the
/// stack became ready.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// Seconds after the first release.
    pub at_s: f64,
    /// What to do.
    pub action: FaultAction,
    /// Which process (`fin-plant`, `fin-valve`, `fin-controller`, `fin-logger`); `core` for a
    /// hog.
    pub process: &'static str,
    /// The core a hog takes.
    #[serde(default)]
    pub core: Option<usize>,
    /// How long a hog or stall lasts, ms (0 for the others).
    #[serde(default)]
    pub duration_ms: f64,
    /// The one fin whose process it acts on (`plant/<fin>`); `None`: every fin's.
    #[serde(default)]
    pub fin: Option<u32>,
    /// A hog's SCHED_FIFO priority (`:fifo<P>`); `None`: the sentinels' own.
    #[serde(default)]
    pub priority: Option<i32>,
    /// A stall asleep (`:sleep`, a blocking call inside the cycle) rather than burning CPU.
    #[serde(default)]
    pub sleep: bool,
}

impl FromStr for Fault {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let rule = "must look like kill:plant@2.5 (actions kill, term, restart, and unplug, replug of hardware; processes plant, plant/<fin>, valve, controller, logger, hardware, hardware/<fin>; seconds >= 0), hog:core1@2+50ms[:fifo<1..=99>] or stall:controller@2+30ms[:sleep]";
        let bad = || format!("--fault {s:?}: {rule}");
        let (action, rest) = s.split_once(':').ok_or_else(bad)?;
        let (target, when) = rest.split_once('@').ok_or_else(bad)?;
        let (target, fin) = match target.split_once('/') {
            Some((t @ ("plant" | "hardware"), id)) => (t, Some(id.parse::<u32>().map_err(|_| bad())?)),
            Some(_) => return Err(bad()),
            None => (target, None),
        };
        let action = match action {
            "kill" => FaultAction::Kill,
            "term" => FaultAction::Term,
            "restart" => FaultAction::Restart,
            "unplug" => FaultAction::Unplug,
            "replug" => FaultAction::Replug,
            "hog" => FaultAction::Hog,
            "stall" => FaultAction::Stall,
            _ => return Err(bad()),
        };
        let timed = matches!(action, FaultAction::Hog | FaultAction::Stall);
        let (when, option) = match when.split_once(':') {
            Some((w, o)) if timed => (w, Some(o)),
            Some(_) => return Err(bad()),
            None => (when, None),
        };
        let (priority, sleep) = match (action, option) {
            (_, None) => (None, false),
            (FaultAction::Stall, Some("sleep")) => (None, true),
            (FaultAction::Hog, Some(o)) => {
                let p = o.strip_prefix("fifo").and_then(|p| p.parse::<i32>().ok()).ok_or_else(bad)?;
                if !(1..=99).contains(&p) {
                    return Err(bad());
                }
                (Some(p), false)
            }
            _ => return Err(bad()),
        };
        let (at, duration_ms) = if timed {
            let (at, length) = when.split_once('+').ok_or_else(bad)?;
            let ms: f64 = length.strip_suffix("ms").and_then(|v| v.parse().ok()).ok_or_else(bad)?;
            if !(ms.is_finite() && ms > 0.0 && ms <= 10_000.0) {
                return Err(format!("--fault {s:?}: the length must satisfy 0 < ms <= 10000"));
            }
            (at, ms)
        } else {
            (when, 0.0)
        };
        let (process, core) = match (action, target) {
            (FaultAction::Hog, t) => {
                let core = t.strip_prefix("core").and_then(|c| c.parse().ok()).ok_or_else(bad)?;
                ("core", Some(core))
            }
            (FaultAction::Stall, "controller") => ("fin-controller", None),
            (FaultAction::Stall, _) => return Err(bad()),
            (_, "plant") => ("fin-plant", None),
            (_, "valve") => ("fin-valve", None),
            (_, "controller") => ("fin-controller", None),
            (_, "logger") => ("fin-logger", None),
            (_, "hardware") => ("fin-hw", None),
            (_, "bridge") => ("fin-bridge", None),
            _ => return Err(bad()),
        };
        if matches!(action, FaultAction::Unplug | FaultAction::Replug) && process != "fin-hw" {
            return Err(bad());
        }
        let at_s: f64 = at.parse().map_err(|_| bad())?;
        if !(at_s.is_finite() && at_s >= 0.0) {
            return Err(bad());
        }
        Ok(Self { at_s, action, process, core, duration_ms, fin, priority, sleep })
    }
}

impl std::fmt::Display for Fault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = match self.action {
            FaultAction::Kill => "kill",
            FaultAction::Term => "term",
            FaultAction::Restart => "restart",
            FaultAction::Unplug => "unplug",
            FaultAction::Replug => "replug",
            FaultAction::Hog => "hog",
            FaultAction::Stall => "stall",
        };
        let process = if self.process == "fin-hw" { "hardware" } else { self.process.trim_start_matches("fin-") };
        let process = match self.fin {
            Some(id) => format!("{process}/{id}"),
            None => process.to_string(),
        };
        match (self.action, self.core) {
            (FaultAction::Hog, Some(core)) => {
                write!(f, "{a}:core{core}@{}+{}ms", self.at_s, self.duration_ms)?;
                self.priority.map_or(Ok(()), |p| write!(f, ":fifo{p}"))
            }
            (FaultAction::Stall, _) => {
                write!(
                    f,
                    "{a}:{process}@{}+{}ms{}",
                    self.at_s,
                    self.duration_ms,
                    if self.sleep { ":sleep" } else { "" }
                )
            }
            _ => write!(f, "{a}:{process}@{}", self.at_s),
        }
    }
}

/// A fault as it was carried out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultEvent {
    /// The plan step.
    pub fault: String,
    /// When it was carried out, CLOCK_MONOTONIC ns.
    pub at_ns: u64,
    /// The process's pid after the step (a restart's new pid), if running.
    pub pid: Option<u32>,
}

/// The samples of one run the analysis needs, from every recording segment.
#[derive(Debug, Default)]
struct Recorded {
    /// (release_ns, k, flags) of each telemetry sample, by release time.
    telemetry: Vec<(u64, u64, u32)>,
    /// (applied_ns, flags) of each valve sample, by time.
    valve: Vec<(u64, u32)>,
    /// (written_ns) of each command.
    commands: Vec<u64>,
}

/// The samples of `recording` (of fin `fin` only, when given).
fn index_recording(recording: &[RecordedMessage], fin: Option<u32>) -> Recorded {
    let mut r = Recorded::default();
    for m in recording.iter().filter(|m| fin.is_none() || m.fin == fin) {
        match m.topic.as_str() {
            "telemetry" => r.telemetry.push((m.u64("release_ns"), m.u64("k"), m.u64("flags") as u32)),
            "valve" => r.valve.push((m.u64("applied_ns"), m.u64("flags") as u32)),
            "command" => r.commands.push(m.u64("written_ns")),
            _ => {}
        }
    }
    r.telemetry.sort_unstable();
    r.valve.sort_unstable();
    r.commands.sort_unstable();
    r
}

fn ms(from_ns: u64, to_ns: u64) -> f64 {
    to_ns.saturating_sub(from_ns) as f64 / 1e6
}

/// Measures the reaction to each carried-out fault from the run's recording (every segment,
/// [`finstack_data::recording::read_run_recording`]). `lost` is the logger gap list of the merged
/// summary (topic → lost samples).
pub fn analyse(
    events: &[FaultEvent],
    recording: &[RecordedMessage],
    lost: &BTreeMap<String, u64>,
) -> Vec<FaultReaction> {
    let all = index_recording(recording, None);
    events
        .iter()
        .map(|e| {
            let fault: Fault = e.fault.parse().expect("events come from parsed faults");
            let one_fin = fault.fin.map(|fin| index_recording(recording, Some(fin)));
            let rec = one_fin.as_ref().unwrap_or(&all);
            let first_telemetry_after =
                |t: u64, pred: &dyn Fn(u32) -> bool| rec.telemetry.iter().find(|(r, _, f)| *r >= t && pred(*f));
            let k_at = |t: u64| rec.telemetry.iter().rev().find(|(r, _, _)| *r < t).map(|(_, k, _)| *k);
            let valve_after =
                |t: u64, flag: u32| rec.valve.iter().find(|(v, f)| *v >= t && f & flag != 0).map(|(v, _)| *v);
            let t0 = e.at_ns;
            let telemetry = |pred: &dyn Fn(u32) -> bool| {
                first_telemetry_after(t0, pred).map(|(r, k, _)| (*r, k_at(t0).map(|k0| k.saturating_sub(k0))))
            };
            let valve = |flag| valve_after(t0, flag).map(|t| (t, None));
            // (when and after how many cycles it was observed, what it is, what its absence means)
            if matches!(fault.action, FaultAction::Hog | FaultAction::Stall) {
                // classified against the attributed misses by `classify_stalls`
                return FaultReaction {
                    fault: e.fault.clone(),
                    reaction: "no deadline miss in the stall's window".into(),
                    latency_ms: None,
                    cycles: None,
                    causes: Some(ByCause::default()),
                    details: BTreeMap::new(),
                    by: Vec::new(),
                };
            }
            let (observed, seen, missing) = match (fault.action, fault.process) {
                (FaultAction::Kill | FaultAction::Term, "fin-plant") => (
                    telemetry(&|f| f & command_flags::HOLD != 0),
                    "controller holds (u = 0, observer frozen)",
                    "controller did not hold (not recorded)",
                ),
                (FaultAction::Restart, "fin-plant") => (
                    telemetry(&|f| f & command_flags::HOLD == 0),
                    "control resumes (ẑ1 re-seeded from y)",
                    "control did not resume (not recorded)",
                ),
                (FaultAction::Kill | FaultAction::Term, "fin-valve") => (
                    telemetry(&|f| f & command_flags::NO_ACTUATION != 0),
                    "controller flags missing actuation",
                    "missing actuation not flagged (not recorded)",
                ),
                (FaultAction::Restart, "fin-valve") => (
                    valve(valve_flags::FROM_COMMAND),
                    "valve driver applies commands again",
                    "no command applied after the restart (not recorded)",
                ),
                (FaultAction::Kill | FaultAction::Term, "fin-controller") => (
                    valve(valve_flags::WATCHDOG_VENTED),
                    "valve watchdog vents both channels",
                    "no watchdog vent recorded",
                ),
                (FaultAction::Kill | FaultAction::Term | FaultAction::Unplug, "fin-hw") => (
                    telemetry(&|f| f & command_flags::HOLD != 0),
                    "controller holds (no state from the device)",
                    "controller did not hold (it follows another source, or not recorded)",
                ),
                (FaultAction::Restart | FaultAction::Replug, "fin-hw") => (
                    telemetry(&|f| f & command_flags::HOLD == 0),
                    "control resumes on the device (0 V written first, ẑ1 re-seeded from y)",
                    "control did not resume (not recorded)",
                ),
                (_, "fin-bridge") => {
                    return FaultReaction {
                        fault: e.fault.clone(),
                        reaction: "the loop does not wait on the bridge; remote subscribers miss what it did not forward (bridge.json counts)".into(),
                        latency_ms: None,
                        cycles: None,
                        causes: None,
                        details: BTreeMap::new(),
                        by: Vec::new(),
                    };
                }
                (FaultAction::Restart, "fin-controller") => (
                    rec.commands.iter().find(|t| **t >= t0).map(|t| (*t, None)),
                    "restarted controller commands again",
                    "no command after the restart (not recorded)",
                ),
                (_, _) => {
                    let total: u64 = lost.values().sum();
                    let per: Vec<String> = lost.iter().map(|(t, n)| format!("{t} {n}")).collect();
                    let reaction = format!(
                        "recording continues in a new segment; {total} samples not recorded ({})",
                        per.join(", ")
                    );
                    return FaultReaction {
                        fault: e.fault.clone(),
                        reaction,
                        latency_ms: None,
                        cycles: None,
                        causes: None,
                        details: BTreeMap::new(),
                        by: Vec::new(),
                    };
                }
            };
            FaultReaction {
                fault: e.fault.clone(),
                reaction: if observed.is_some() { seen } else { missing }.into(),
                latency_ms: observed.map(|(t, _)| ms(t0, t)),
                cycles: observed.and_then(|(_, k)| k),
                causes: None,
                details: BTreeMap::new(),
                by: Vec::new(),
            }
        })
        .collect()
}

/// Fills in the reaction to each hog and stall of `events` (the entries of `reactions` with
/// `causes`): the misses and skips of `deadline` whose window overlaps the stall's, by cause.
pub fn classify_stalls(reactions: &mut [FaultReaction], events: &[FaultEvent], deadline: &DeadlineSection) {
    for (r, e) in reactions.iter_mut().zip(events) {
        let Ok(fault) = e.fault.parse::<Fault>() else { continue };
        if !matches!(fault.action, FaultAction::Hog | FaultAction::Stall) {
            continue;
        }
        let (from, to) = (e.at_ns, e.at_ns + (fault.duration_ms * 1e6) as u64);
        let hit: Vec<&MissEvent> = [&deadline.miss_events, &deadline.actuation_miss_events, &deadline.skip_events]
            .into_iter()
            .flatten()
            .filter(|m| m.release_ns <= to && m.release_ns + m.value_ns >= from)
            .collect();
        let mut by = ByCause::default();
        hit.iter().for_each(|m| by.add(m.cause, 1));
        r.causes = Some(by);
        r.details = finstack_data::attribution::by_detail(hit.iter().copied());
        r.by = hit.iter().filter_map(|m| m.by.clone()).collect();
        r.by.sort();
        r.by.dedup();
        if let Some(first) = hit.iter().min_by_key(|m| m.release_ns) {
            r.latency_ms = Some(ms(from, first.release_ns + first.value_ns));
            r.reaction = format!(
                "{} misses and skips in the stall's window: {} the platform's, {} the stack's, {} unexplained",
                hit.len(),
                by.platform,
                by.stack,
                by.unexplained
            );
        }
    }
}

/// Why a fault plan does not fit its run (a usage error: `finstack run` exits 2 with it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The fault names a fin the stack does not drive.
    #[error("--fault {fault}: fin {fin} is not one of this stack's fins {first}..={last}")]
    NotOurFin {
        /// The fault as written.
        fault: String,
        /// The fin it names.
        fin: u32,
        /// The stack's first fin.
        first: u32,
        /// The stack's last fin.
        last: u32,
    },
    /// The fault comes after the run has ended.
    #[error("--fault {fault}: at {at_s} s lies beyond the run (loop.duration_s = {duration_s} s)")]
    BeyondRun {
        /// The fault as written.
        fault: String,
        /// When it is planned, s.
        at_s: f64,
        /// The run's length, s.
        duration_s: f64,
    },
    /// A hog on a core this machine does not have.
    #[error("--fault {fault}: this machine has cores 0..={last_core}")]
    NoSuchCore {
        /// The fault as written.
        fault: String,
        /// The machine's last core.
        last_core: usize,
    },
    /// A replug with no unplug before it.
    #[error("--fault {fault}: replugs without an earlier unplug in the plan")]
    ReplugWithoutUnplug {
        /// The fault as written.
        fault: String,
    },
    /// A restart of a process the plan did not stop.
    #[error("--fault {fault}: restarts {process} without an earlier kill or term of it in the plan")]
    RestartWithoutStop {
        /// The fault as written.
        fault: String,
        /// The process.
        process: &'static str,
    },
    /// The fault names a process this run does not start.
    #[error("--fault {fault}: this run has no {process} (see --plant)")]
    NoSuchProcess {
        /// The fault as written.
        fault: String,
        /// The process.
        process: &'static str,
    },
}

/// Checks that a fault plan fits its run: every step within `loop.duration_s` and on one of
/// the stack's fins, a hog on a core this machine has, a restart only of a process the plan
/// stopped before (a replug only after an unplug), and only processes the run starts
/// (`runs("fin-hw")`, `runs("fin-plant")`: the plant source decides).
pub fn check_plan(cfg: &Config, faults: &[Fault], runs: impl Fn(&str) -> bool) -> Result<(), PlanError> {
    let mut plan = faults.to_vec();
    plan.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    let fins = cfg.fin_ids();
    let mut stopped: Vec<&str> = Vec::new();
    for f in &plan {
        let fault = f.to_string();
        if let Some(fin) = f.fin.filter(|id| !fins.contains(id)) {
            return Err(PlanError::NotOurFin { fault, fin, first: fins[0], last: fins[fins.len() - 1] });
        }
        if f.at_s > cfg.loop_.duration_s {
            return Err(PlanError::BeyondRun { fault, at_s: f.at_s, duration_s: cfg.loop_.duration_s });
        }
        match f.action {
            FaultAction::Hog => {
                let cores = finstack_rt::platform::online_cores();
                if f.core.is_some_and(|c| c >= cores) {
                    return Err(PlanError::NoSuchCore { fault, last_core: cores - 1 });
                }
            }
            FaultAction::Stall => {}
            FaultAction::Kill | FaultAction::Term => stopped.push(f.process),
            FaultAction::Unplug => stopped.push(UNPLUGGED),
            FaultAction::Replug => match stopped.iter().position(|p| *p == UNPLUGGED) {
                Some(i) => {
                    stopped.remove(i);
                }
                None => return Err(PlanError::ReplugWithoutUnplug { fault }),
            },
            FaultAction::Restart => match stopped.iter().position(|p| *p == f.process) {
                Some(i) => {
                    stopped.remove(i);
                }
                None => return Err(PlanError::RestartWithoutStop { fault, process: f.process }),
            },
        }
    }
    if let Some(f) = faults.iter().find(|f| matches!(f.process, "fin-hw" | "fin-plant") && !runs(f.process)) {
        return Err(PlanError::NoSuchProcess { fault: f.to_string(), process: f.process });
    }
    Ok(())
}

/// What an unplug stops, in [`check_plan`]'s list of stopped processes.
const UNPLUGGED: &str = "fin-hw (unplugged)";
