//! Whose was each miss: the platform's, the stack's, or unexplained — each with its
//! evidence, and never a default.
//!
//! The primary evidence is the late thread's own record of its cycle
//! ([`finstack_rt::evidence::CycleEvidence`]): where the time from release to publish went.
//! Each part is charged to one bucket:
//!
//! | part of the response | measured as | bucket, kind or reason |
//! |---|---|---|
//! | woken, waiting for the CPU | run delay from the wake-up to running | platform, `preempted` |
//! | runnable in the cycle, not running | run delay in the cycle | platform, `preempted` |
//! | current but not running, no voluntary switch | cycle − CPU − run delay | platform, `stolen` |
//! | the thread's own CPU time | `CLOCK_THREAD_CPUTIME_ID` | stack, `compute` |
//! | asleep in the lockstep wait for the plant | wall time of the wait | stack, `waiting` |
//! | asleep otherwise (a voluntary switch) | cycle − CPU − run delay − wait | stack, `blocked` |
//! | the timer's interrupt late (asleep past the release, not yet woken) | wake lateness − its run delay | platform, `timer_late`, as far as a sentinel stall of the core covers it; unexplained beyond |
//! | never asleep since the previous publish (no voluntary switch): the release found it current | wake lateness − its run delay | stack, `compute`, for its CPU time certainly after the release; platform, `stolen`, for what even all its CPU time since the publish cannot cover; unexplained between |
//!
//! The miss goes to the bucket with the most time; a tie, or a miss without evidence that
//! no sentinel stall covers, is `unexplained`. The valve driver's actuation miss of a command
//! written on time is split the same way over its hop, from the command's write to the
//! valve's publish, by the valve driver's own clocks; a late timer is then a late event
//! (`woken_late`). A miss with no evidence of its own (a miss past the kept events, an older
//! report) is the platform's (`core_stalled`) when the sentinels' stalls on its cores cover
//! its overrun, and unexplained otherwise.
//!
//! A sentinel ([`finstack_stack::sentinel`]) is a timer loop above every stack process on a
//! core: a stall it saw means the core ran nothing of lower priority meanwhile. Its stall is
//! certain from its release to its late wake-up, and may have begun as early as its previous
//! wake-up; overlaps with a miss window are measured and summed, with that bound.
//!
//! A kernel trace (`finstack run --trace`, [`TraceVerdict`]) names who held the core: a
//! process of the stack's own makes a preemption the stack's (`own_process`); another
//! names the preemptor.
//!
//! ```
//! use finstack_data::attribution::{attribute, Cause, CoreStalls, PlatformKind, StackReason};
//! use finstack_rt::evidence::CycleEvidence;
//! use finstack_rt::latency::Outlier;
//! // A 14 ms response at a 10 ms deadline: woken on time, then 13 ms runnable behind another task.
//! let evidence = CycleEvidence {
//!     measured: true, wake_late_ns: 13_050_000, wake_run_delay_ns: 13_000_000,
//!     cycle_ns: 950_000, cpu_ns: 40_000, ..Default::default()
//! };
//! let miss = Outlier::new(7, 1_000_000_000, 14_000_000).with_evidence(evidence);
//! let e = attribute(&miss, 10_000_000, &[1], &CoreStalls::default());
//! assert_eq!((e.cause, e.kind), (Cause::Platform, Some(PlatformKind::Preempted)));
//! // The same response spent computing: the stack's.
//! let evidence = CycleEvidence { measured: true, cycle_ns: 14_000_000, cpu_ns: 13_990_000, ..Default::default() };
//! let e = attribute(&miss.with_evidence(evidence), 10_000_000, &[1], &CoreStalls::default());
//! assert_eq!((e.cause, e.reason), (Cause::Stack, Some(StackReason::Compute)));
//! // No evidence and no stall: unexplained, never the stack's by default.
//! let e = attribute(&Outlier::new(7, 1_000_000_000, 14_000_000), 10_000_000, &[1], &CoreStalls::default());
//! assert_eq!(e.cause, Cause::Unexplained);
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use finstack_rt::evidence::CycleEvidence;
use finstack_rt::latency::Outlier;

mod stalls;
mod verdict;
pub use stalls::{CoreStalls, StallOverlap};
pub use verdict::{apply_verdict, TraceHolder, TraceVerdict};

/// Whose a miss was.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cause {
    /// The platform's: the core was taken from the stack (with a [`PlatformKind`]).
    Platform,
    /// The stack's own (with a [`StackReason`]).
    Stack,
    /// No evidence shows whose: kept apart, never merged into either.
    #[default]
    Unexplained,
}

impl Cause {
    /// `platform`, `stack` or `unexplained`.
    pub fn name(self) -> &'static str {
        match self {
            Cause::Platform => "platform",
            Cause::Stack => "stack",
            Cause::Unexplained => "unexplained",
        }
    }
}

/// How the platform took the time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlatformKind {
    /// The vCPU was not running: the thread was current but got no CPU time.
    Stolen,
    /// Another task ran while the thread was runnable.
    Preempted,
    /// Interrupt handlers ran in the window (seen in a kernel trace).
    Interrupts,
    /// The timer's interrupt came late, and a sentinel saw the core stalled then.
    TimerLate,
    /// The event that wakes the thread (the controller's notify, for the valve driver) reached
    /// it late, and a sentinel saw the core stalled then.
    WokenLate,
    /// A sentinel saw the core taken from every task; nothing finer is known.
    CoreStalled,
}

impl PlatformKind {
    /// The name in `summary.json`.
    pub fn name(self) -> &'static str {
        match self {
            PlatformKind::Stolen => "stolen",
            PlatformKind::Preempted => "preempted",
            PlatformKind::Interrupts => "interrupts",
            PlatformKind::TimerLate => "timer_late",
            PlatformKind::WokenLate => "woken_late",
            PlatformKind::CoreStalled => "core_stalled",
        }
    }
}

/// What of the stack's own took the time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StackReason {
    /// The controller's own CPU time.
    Compute,
    /// It slept inside its cycle (a voluntary switch).
    Blocked,
    /// In lockstep, it waited for the plant's state.
    Waiting,
    /// Another process of the stack held the core (seen in a kernel trace).
    OwnProcess,
}

impl StackReason {
    /// The name in `summary.json`.
    pub fn name(self) -> &'static str {
        match self {
            StackReason::Compute => "compute",
            StackReason::Blocked => "blocked",
            StackReason::Waiting => "waiting",
            StackReason::OwnProcess => "own_process",
        }
    }
}

/// A miss's time, ns, by the bucket each part was charged to.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shares {
    /// The platform's parts.
    pub platform_ns: u64,
    /// The stack's parts.
    pub stack_ns: u64,
    /// Parts no evidence explains.
    pub unexplained_ns: u64,
}

impl Shares {
    /// The bucket with the most time: the platform's or the stack's when it has more than
    /// each of the other two, else (a tie included) unexplained.
    pub fn bucket(&self) -> Cause {
        if self.platform_ns > self.stack_ns && self.platform_ns > self.unexplained_ns {
            Cause::Platform
        } else if self.stack_ns > self.platform_ns && self.stack_ns > self.unexplained_ns {
            Cause::Stack
        } else {
            Cause::Unexplained
        }
    }
}

/// One miss (or skip), with its cause and the evidence.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MissEvent {
    /// Cycle index.
    pub k: u64,
    /// Release time, CLOCK_MONOTONIC ns.
    pub release_ns: u64,
    /// The measured value (response, actuation or cycle length), ns.
    pub value_ns: u64,
    /// Whose it was.
    #[serde(default)]
    pub cause: Cause,
    /// The platform's: how.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<PlatformKind>,
    /// The stack's: why.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<StackReason>,
    /// Who held the core, when a kernel trace named it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by: Option<String>,
    /// The kernel trace's verdict on the window (`misses/k<k>.txt`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub verdict: Option<String>,
    /// The time charged to each bucket.
    #[serde(default)]
    pub shares: Shares,
    /// Sentinel stalls on the miss's cores inside the miss, summed, ns: certain…
    #[serde(default)]
    pub core_stall_ns: u64,
    /// … and at most (from each stall's previous sentinel wake-up).
    #[serde(default)]
    pub core_stall_bound_ns: u64,
    /// The core of those stalls, or the late process's core when none.
    #[serde(default)]
    pub core: Option<u32>,
    /// The late thread's own record of the cycle.
    #[serde(default, skip_serializing_if = "CycleEvidence::is_unmeasured")]
    pub evidence: CycleEvidence,
}

impl MissEvent {
    /// The overrun beyond `limit_ns` (the deadline, or the period for a skip).
    pub fn overrun_ns(&self, limit_ns: u64) -> u64 {
        self.value_ns.saturating_sub(limit_ns)
    }

    /// `platform/<kind>`, `stack/<reason>` or `unexplained`.
    pub fn detail(&self) -> String {
        match (self.cause, self.kind, self.reason) {
            (Cause::Platform, Some(k), _) => format!("platform/{}", k.name()),
            (Cause::Stack, _, Some(r)) => format!("stack/{}", r.name()),
            (c, _, _) => c.name().to_string(),
        }
    }
}

/// Misses by cause; `platform + stack + unexplained` is the number attributed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ByCause {
    /// The platform's.
    pub platform: u64,
    /// The stack's own.
    pub stack: u64,
    /// Neither shown.
    #[serde(default)]
    pub unexplained: u64,
}

impl ByCause {
    /// Counts `events`.
    pub fn of(events: &[MissEvent]) -> Self {
        let mut b = Self::default();
        for e in events {
            b.add(e.cause, 1);
        }
        b
    }

    /// Adds `n` misses of `cause`.
    pub fn add(&mut self, cause: Cause, n: u64) {
        match cause {
            Cause::Platform => self.platform += n,
            Cause::Stack => self.stack += n,
            Cause::Unexplained => self.unexplained += n,
        }
    }

    /// The sum of all three.
    pub fn total(&self) -> u64 {
        self.platform + self.stack + self.unexplained
    }

    /// Adds another count.
    pub fn merge(&mut self, other: &ByCause) {
        self.platform += other.platform;
        self.stack += other.stack;
        self.unexplained += other.unexplained;
    }
}

/// `events` counted by [`MissEvent::detail`].
pub fn by_detail<'a>(events: impl IntoIterator<Item = &'a MissEvent>) -> BTreeMap<String, u64> {
    let mut m = BTreeMap::new();
    for e in events {
        *m.entry(e.detail()).or_insert(0) += 1;
    }
    m
}

/// Attributes `miss` (over `limit_ns`: the deadline, or the period for a skip) on the cores
/// its chain ran on (the late process's first), by the rules of this module.
pub fn attribute(miss: &Outlier, limit_ns: u64, cores: &[u32], stalls: &CoreStalls) -> MissEvent {
    let e = &miss.evidence;
    if e.measured && e.woken_by_ns > miss.release_ns {
        return attribute_woken(miss, limit_ns, cores, stalls);
    }
    let (from, to) = (miss.release_ns, miss.release_ns + miss.value_ns);
    let (core, overlap) = stalls.best_overlap(cores, from, to);
    let mut event = MissEvent {
        k: miss.k,
        release_ns: miss.release_ns,
        value_ns: miss.value_ns,
        cause: Cause::Unexplained,
        kind: None,
        reason: None,
        by: None,
        verdict: None,
        shares: Shares::default(),
        core_stall_ns: overlap.certain_ns,
        core_stall_bound_ns: overlap.bound_ns,
        core,
        evidence: miss.evidence,
    };
    let e = &miss.evidence;
    if !e.measured {
        let overrun = miss.value_ns.saturating_sub(limit_ns);
        if overrun > 0 && overlap.bound_ns >= overrun {
            event.cause = Cause::Platform;
            event.kind = Some(PlatformKind::CoreStalled);
            event.shares.platform_ns = overlap.bound_ns.min(miss.value_ns);
        }
        event.shares.unexplained_ns = miss.value_ns - event.shares.platform_ns;
        return event;
    }
    // the wake-up: asleep past the release until the timer's interrupt woke it, then runnable
    let mut timer_late = e.wake_late_ns.saturating_sub(e.wake_run_delay_ns);
    // … unless it never slept since the previous publish: then the release found it still
    // current, and that time was its CPU, or neither CPU nor runnable (stolen). Only what
    // falls after the release for certain is charged: CPU beyond the time before it, and
    // what even all its CPU cannot cover; the rest stays unexplained.
    let (mut overran_cpu, mut overran_stolen) = (0, 0);
    // (A thread woken by an event that came while it was still busy with its previous
    // wake-up has no clocks over the part before they were read: the rule does not apply.)
    if e.since_publish_measured
        && e.since_publish_voluntary == 0
        && timer_late > 0
        && e.since_publish_ns >= e.wake_late_ns
    {
        let before_release = e.since_publish_ns.saturating_sub(e.wake_late_ns);
        overran_cpu = e.since_publish_cpu_ns.saturating_sub(before_release).min(timer_late);
        overran_stolen = timer_late.saturating_sub(e.since_publish_cpu_ns.min(timer_late));
        timer_late = 0;
    }
    let overran_unknown =
        e.wake_late_ns.saturating_sub(e.wake_run_delay_ns) - timer_late - overran_cpu - overran_stolen;
    let wake_stall = core.map_or_else(StallOverlap::default, |c| stalls.overlap(c, from, from + timer_late));
    let timer_late_shown = timer_late.min(wake_stall.bound_ns);
    // the cycle: on the CPU, runnable, or neither (asleep with a voluntary switch, else stolen)
    let off = e.off_cpu_ns();
    let (waiting, blocked, stolen) = if e.voluntary_switches == 0 {
        (0, 0, off)
    } else {
        let waiting = e.lockstep_wait_ns.min(off);
        (waiting, off - waiting, 0)
    };
    let platform = [
        (PlatformKind::Preempted, e.wake_run_delay_ns + e.run_delay_ns),
        (PlatformKind::Stolen, stolen + overran_stolen),
        (PlatformKind::TimerLate, timer_late_shown),
    ];
    let stack = [
        (StackReason::Compute, e.cpu_ns + overran_cpu),
        (StackReason::Waiting, waiting),
        (StackReason::Blocked, blocked),
    ];
    // A skip's value runs to the cycle's end, past the publish the record ends at: that
    // part has no evidence.
    let unrecorded = miss.value_ns.saturating_sub(e.wake_late_ns + e.cycle_ns);
    event.shares = Shares {
        platform_ns: platform.iter().map(|p| p.1).sum(),
        stack_ns: stack.iter().map(|p| p.1).sum(),
        unexplained_ns: timer_late - timer_late_shown + overran_unknown + unrecorded,
    };
    event.cause = event.shares.bucket();
    match event.cause {
        Cause::Platform => event.kind = platform.iter().max_by_key(|p| p.1).map(|p| p.0),
        Cause::Stack => event.reason = stack.iter().max_by_key(|p| p.1).map(|p| p.0),
        Cause::Unexplained => {}
    }
    event
}

/// A miss of a thread woken by another's event (the valve driver's actuation, [`CycleEvidence::
/// woken`]): the time before the event's cause (the command's write) is the sender's, and
/// when that stayed within the limit the whole overrun lies in the hop from the write to the
/// end, which its own evidence splits as [`attribute`] splits a cycle (a wake-up late beyond
/// the sentinels' stalls is `woken_late` as far as they cover it). A sender's part past the
/// limit is not this evidence's to explain: unexplained.
fn attribute_woken(miss: &Outlier, limit_ns: u64, cores: &[u32], stalls: &CoreStalls) -> MissEvent {
    let sender_ns = miss.evidence.woken_by_ns - miss.release_ns;
    let hop =
        Outlier { release_ns: miss.evidence.woken_by_ns, value_ns: miss.value_ns.saturating_sub(sender_ns), ..*miss };
    let mut event = attribute(
        &Outlier { evidence: CycleEvidence { woken_by_ns: 0, ..miss.evidence }, ..hop },
        limit_ns.saturating_sub(sender_ns),
        cores,
        stalls,
    );
    if event.kind == Some(PlatformKind::TimerLate) {
        event.kind = Some(PlatformKind::WokenLate);
    }
    let late_sender = sender_ns.saturating_sub(limit_ns);
    if late_sender > 0 {
        event.shares.unexplained_ns += late_sender;
        let s = event.shares;
        if s.unexplained_ns >= s.platform_ns.max(s.stack_ns) {
            (event.cause, event.kind, event.reason) = (Cause::Unexplained, None, None);
        }
    }
    (event.release_ns, event.value_ns, event.evidence) = (miss.release_ns, miss.value_ns, miss.evidence);
    let full = stalls.best_overlap(cores, miss.release_ns, miss.release_ns + miss.value_ns);
    (event.core_stall_ns, event.core_stall_bound_ns) = (full.1.certain_ns, full.1.bound_ns);
    event
}

/// Settles an unexplained actuation miss of an on-time command (`event`, [`attribute`] of the
/// valve driver's hop) with the command's own response (`sender`: [`attribute`] of the
/// controller's cycle from its telemetry evidence, which every cycle records). An ordinary hop
/// after a response that was late but within the deadline is a miss whose budget the response
/// spent: the two are one chain, so their parts are summed and the bucket with the most time
/// takes it, with the kind or reason of the larger part. A miss already shown the platform's or
/// the stack's by its hop is left as it is.
///
/// ```
/// use finstack_data::attribution::{settle_with_sender, Cause, MissEvent, PlatformKind, Shares};
/// let hop = MissEvent {
///     k: 9, release_ns: 0, value_ns: 10_050_000, cause: Cause::Unexplained, kind: None, reason: None,
///     by: None, verdict: None, core_stall_ns: 0, core_stall_bound_ns: 0, core: Some(0),
///     shares: Shares { platform_ns: 0, stack_ns: 30_000, unexplained_ns: 70_000 },
///     evidence: Default::default(),
/// };
/// // the response: 9.95 ms, 9.9 ms of it a late timer a sentinel saw
/// let response = MissEvent {
///     value_ns: 9_950_000, cause: Cause::Platform, kind: Some(PlatformKind::TimerLate),
///     shares: Shares { platform_ns: 9_900_000, stack_ns: 50_000, unexplained_ns: 0 },
///     ..hop.clone()
/// };
/// let mut e = hop.clone();
/// settle_with_sender(&mut e, &response);
/// assert_eq!((e.cause, e.kind), (Cause::Platform, Some(PlatformKind::TimerLate)));
/// assert_eq!(e.shares.platform_ns, 9_900_000);
/// ```
pub fn settle_with_sender(event: &mut MissEvent, sender: &MissEvent) {
    if event.cause != Cause::Unexplained {
        return;
    }
    let (hop, resp) = (event.shares, sender.shares);
    let s = Shares {
        platform_ns: hop.platform_ns + resp.platform_ns,
        stack_ns: hop.stack_ns + resp.stack_ns,
        unexplained_ns: hop.unexplained_ns + resp.unexplained_ns,
    };
    event.shares = s;
    event.cause = s.bucket();
    match event.cause {
        Cause::Platform if resp.platform_ns >= hop.platform_ns => {
            event.kind = sender.kind;
            event.by.clone_from(&sender.by);
        }
        Cause::Stack if resp.stack_ns >= hop.stack_ns => event.reason = sender.reason,
        _ => {}
    }
}

/// [`attribute`] for each of `misses`.
pub fn attribute_all(misses: &[Outlier], limit_ns: u64, cores: &[u32], stalls: &CoreStalls) -> Vec<MissEvent> {
    misses.iter().map(|m| attribute(m, limit_ns, cores, stalls)).collect()
}

#[cfg(test)]
mod tests;
