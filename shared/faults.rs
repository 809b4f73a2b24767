//! Fault rehearsal for `finstack run --fault …`: a plan of process kills and restarts at given
//! times, and, after the run, the reaction each one caused, measured from the recording.
//!
//! ```
//! use finstack::faults::{Fault, FaultAction};
//! let f: Fault = "kill:plant@2.5".parse().unwrap();
//! assert_eq!((f.action, f.process, f.at_s), (FaultAction::Kill, "fin-plant", 2.5));
//! ```
//!
//! Reactions (DESIGN.md §2, the fault-tolerance issue):
//! - plant killed → the controller holds: time and cycles from the kill to the first HOLD cycle;
//! - plant restarted → control resumes: time to the first cycle without HOLD;
//! - valve driver killed → the controller flags NO_ACTUATION: time to the first flagged cycle;
//! - valve driver restarted → time to its first applied command;
//! - controller killed → the valve driver vents: time to its first WATCHDOG_VENTED sample;
//! - controller restarted → time to its first command;
//! - logger killed/restarted → the samples missing between the recording's segments.

use std::collections::BTreeMap;
use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::samples::{command_flags, valve_flags};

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
}

/// One step of a fault plan: `<kill|term|restart>:<plant|valve|controller|logger>@<seconds>`,
/// seconds after the stack became ready.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// Seconds after the first release.
    pub at_s: f64,
    /// What to do.
    pub action: FaultAction,
    /// Which process (`fin-plant`, `fin-valve`, `fin-controller`, `fin-logger`).
    pub process: &'static str,
}

impl FromStr for Fault {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let rule = "must look like kill:plant@2.5 (actions kill, term, restart; processes plant, valve, controller, logger; seconds >= 0)";
        let bad = || format!("--fault {s:?}: {rule}");
        let (action, rest) = s.split_once(':').ok_or_else(bad)?;
        let (process, at) = rest.split_once('@').ok_or_else(bad)?;
        let action = match action {
            "kill" => FaultAction::Kill,
            "term" => FaultAction::Term,
            "restart" => FaultAction::Restart,
            _ => return Err(bad()),
        };
        let process = match process {
            "plant" => "fin-plant",
            "valve" => "fin-valve",
            "controller" => "fin-controller",
            "logger" => "fin-logger",
            _ => return Err(bad()),
        };
        let at_s: f64 = at.parse().map_err(|_| bad())?;
        if !(at_s.is_finite() && at_s >= 0.0) {
            return Err(bad());
        }
        Ok(Self { at_s, action, process })
    }
}

impl std::fmt::Display for Fault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = match self.action {
            FaultAction::Kill => "kill",
            FaultAction::Term => "term",
            FaultAction::Restart => "restart",
        };
        write!(f, "{a}:{}@{}", self.process.trim_start_matches("fin-"), self.at_s)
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

/// The reaction a fault caused, in `summary.json` (`faults.injected`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultReaction {
    /// The plan step.
    pub fault: String,
    /// What the stack did, in words.
    pub reaction: String,
    /// Time from the fault to the reaction, ms (`None`: not observed).
    pub latency_ms: Option<f64>,
    /// Controller cycles from the fault to the reaction, where that applies.
    pub cycles: Option<u64>,
}

/// The samples of one run the analysis needs, from every recording segment.
#[derive(Debug, Default)]
struct Recorded {
    /// (release_ns, k, flags) of each telemetry sample, by release time.
    telemetry: Vec<(u64, u64, u32)>,
    /// (applied_ns, flags) of each valve sample, by time.
    valve: Vec<(u64, u32)>,
    /// (publish_ns) of each command.
    commands: Vec<u64>,
}

fn read_recordings(dir: &Path) -> Recorded {
    let mut r = Recorded::default();
    for n in 0.. {
        let path = dir.join(crate::recorder::segment_file("recording", "mcap", n));
        let Ok(bytes) = std::fs::read(&path) else { break };
        let Ok(stream) = mcap::MessageStream::new(&bytes) else { continue };
        for msg in stream.map_while(Result::ok) {
            let topic = msg.channel.topic.rsplit('/').next().unwrap_or_default().to_string();
            let Ok(v) = serde_json::from_slice::<serde_json::Value>(&msg.data) else { continue };
            let u = |name: &str| v.get(name).and_then(serde_json::Value::as_u64).unwrap_or(0);
            match topic.as_str() {
                "telemetry" => r.telemetry.push((u("release_ns"), u("k"), u("flags") as u32)),
                "valve" => r.valve.push((u("applied_ns"), u("flags") as u32)),
                "command" => r.commands.push(u("publish_ns")),
                _ => {}
            }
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

/// Measures the reaction to each carried-out fault from the run directory's recordings.
/// `lost` is the logger gap list of the merged summary (topic → lost samples).
pub fn analyse(events: &[FaultEvent], dir: &Path, lost: &BTreeMap<String, u64>) -> Vec<FaultReaction> {
    let rec = read_recordings(dir);
    let first_telemetry_after =
        |t: u64, pred: &dyn Fn(u32) -> bool| rec.telemetry.iter().find(|(r, _, f)| *r >= t && pred(*f));
    let k_at = |t: u64| rec.telemetry.iter().rev().find(|(r, _, _)| *r < t).map(|(_, k, _)| *k);
    events
        .iter()
        .map(|e| {
            let fault: Fault = e.fault.parse().expect("events come from parsed faults");
            let cycles_to = |k: u64| k_at(e.at_ns).map(|k0| k.saturating_sub(k0));
            let none = |what: &str| FaultReaction {
                fault: e.fault.clone(),
                reaction: what.into(),
                latency_ms: None,
                cycles: None,
            };
            match (fault.action, fault.process) {
                (FaultAction::Kill | FaultAction::Term, "fin-plant") => {
                    match first_telemetry_after(e.at_ns, &|f| f & command_flags::HOLD != 0) {
                        Some((r, k, _)) => FaultReaction {
                            fault: e.fault.clone(),
                            reaction: "controller holds (u = 0, observer frozen)".into(),
                            latency_ms: Some(ms(e.at_ns, *r)),
                            cycles: cycles_to(*k),
                        },
                        None => none("controller did not hold (not recorded)"),
                    }
                }
                (FaultAction::Restart, "fin-plant") => {
                    match first_telemetry_after(e.at_ns, &|f| f & command_flags::HOLD == 0) {
                        Some((r, k, _)) => FaultReaction {
                            fault: e.fault.clone(),
                            reaction: "control resumes (ẑ1 re-seeded from y)".into(),
                            latency_ms: Some(ms(e.at_ns, *r)),
                            cycles: cycles_to(*k),
                        },
                        None => none("control did not resume (not recorded)"),
                    }
                }
                (FaultAction::Kill | FaultAction::Term, "fin-valve") => {
                    match first_telemetry_after(e.at_ns, &|f| f & command_flags::NO_ACTUATION != 0) {
                        Some((r, k, _)) => FaultReaction {
                            fault: e.fault.clone(),
                            reaction: "controller flags missing actuation".into(),
                            latency_ms: Some(ms(e.at_ns, *r)),
                            cycles: cycles_to(*k),
                        },
                        None => none("missing actuation not flagged (not recorded)"),
                    }
                }
                (FaultAction::Restart, "fin-valve") => {
                    match rec.valve.iter().find(|(t, f)| *t >= e.at_ns && f & valve_flags::FROM_COMMAND != 0) {
                        Some((t, _)) => FaultReaction {
                            fault: e.fault.clone(),
                            reaction: "valve driver applies commands again".into(),
                            latency_ms: Some(ms(e.at_ns, *t)),
                            cycles: None,
                        },
                        None => none("no command applied after the restart (not recorded)"),
                    }
                }
                (FaultAction::Kill | FaultAction::Term, "fin-controller") => {
                    let vent = valve_flags::WATCHDOG_VENTED;
                    match rec.valve.iter().find(|(t, f)| *t >= e.at_ns && f & vent != 0) {
                        Some((t, _)) => FaultReaction {
                            fault: e.fault.clone(),
                            reaction: "valve watchdog vents both channels".into(),
                            latency_ms: Some(ms(e.at_ns, *t)),
                            cycles: None,
                        },
                        None => none("no watchdog vent recorded"),
                    }
                }
                (FaultAction::Restart, "fin-controller") => match rec.commands.iter().find(|t| **t >= e.at_ns) {
                    Some(t) => FaultReaction {
                        fault: e.fault.clone(),
                        reaction: "restarted controller commands again".into(),
                        latency_ms: Some(ms(e.at_ns, *t)),
                        cycles: None,
                    },
                    None => none("no command after the restart (not recorded)"),
                },
                (_, _) => {
                    let total: u64 = lost.values().sum();
                    let per: Vec<String> = lost.iter().map(|(t, n)| format!("{t} {n}")).collect();
                    FaultReaction {
                        fault: e.fault.clone(),
                        reaction: format!(
                            "recording continues in a new segment; {total} samples not recorded ({})",
                            per.join(", ")
                        ),
                        latency_ms: None,
                        cycles: None,
                    }
                }
            }
        })
        .collect()
}
