//! The kernel trace's evidence on a miss ([`TraceVerdict`], from `fin-tracer`) and how it
//! refines the miss's attribution ([`apply_verdict`]).

use serde::{Deserialize, Serialize};

use super::{Cause, MissEvent, PlatformKind, StackReason};

/// What a kernel trace showed on a miss's core ([`apply_verdict`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TraceVerdict {
    /// Cycle index of the miss.
    pub k: u64,
    /// The core traced.
    pub core: u32,
    /// The one-line verdict.
    pub verdict: String,
    /// The task that held the core longest while the late thread was runnable or woken
    /// late, with its time there, ns.
    pub holder: Option<TraceHolder>,
    /// Interrupt handlers (hard and soft) in the window, ns.
    pub interrupts_ns: u64,
    /// The longest stretch of the window with no event at all on the core, ns.
    #[serde(default)]
    pub silence_ns: u64,
}

/// A task that held a core.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TraceHolder {
    /// Its command name.
    pub comm: String,
    /// Its thread id.
    pub pid: u32,
    /// Whether it is a process of the stack's own (launcher, logger, bridge, tools).
    pub own: bool,
    /// How long it held the core in the window, ns.
    pub ns: u64,
}

/// Refines `event` with the trace's `verdict` on its window: a preemption by a process of the
/// stack's own that covers the overrun becomes the stack's (`own_process`); a preemption names
/// its preemptor when it held the core for at least half the preempted time; an unexplained
/// miss becomes the platform's when another task held the core, or the core recorded nothing
/// at all, for the overrun; interrupt
/// time that covers the overrun, charged to the thread's CPU time (this kernel accounts
/// interrupts to the task they interrupt), makes a compute miss the platform's (`interrupts`).
pub fn apply_verdict(event: &mut MissEvent, limit_ns: u64, verdict: &TraceVerdict) {
    event.verdict = Some(verdict.verdict.clone());
    let overrun = event.overrun_ns(limit_ns);
    if let Some(h) = &verdict.holder {
        let preempted = event.kind == Some(PlatformKind::Preempted) || event.cause == Cause::Unexplained;
        let e = &event.evidence;
        let preempted_ns = if e.measured { e.wake_run_delay_ns + e.run_delay_ns } else { overrun };
        if preempted && h.ns >= preempted_ns / 2 {
            event.by = Some(format!("{} ({})", h.comm, h.pid));
        }
        if h.own && preempted && h.ns >= overrun {
            event.cause = Cause::Stack;
            event.kind = None;
            event.reason = Some(StackReason::OwnProcess);
        } else if !h.own && event.cause == Cause::Unexplained && overrun > 0 && h.ns >= overrun {
            event.cause = Cause::Platform;
            event.kind = Some(PlatformKind::Preempted);
            event.by = Some(format!("{} ({})", h.comm, h.pid));
        }
    }
    // a core with no event at all (no interrupt, no switch) for the overrun, though the
    // controller's timer was due: the vCPU was not running
    if event.cause == Cause::Unexplained && overrun > 0 && verdict.silence_ns >= overrun {
        event.cause = Cause::Platform;
        event.kind = Some(PlatformKind::TimerLate);
    }
    if event.reason == Some(StackReason::Compute) && overrun > 0 && verdict.interrupts_ns >= overrun {
        event.cause = Cause::Platform;
        event.reason = None;
        event.kind = Some(PlatformKind::Interrupts);
    }
}
