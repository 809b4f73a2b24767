//! What the loop measures and counts, and what `fin-controller` writes to `controller.json`.

use super::*;

/// The four per-cycle measures of DESIGN.md §3.
#[derive(Debug, Clone, Default)]
pub struct ControllerHistograms {
    /// actual wake − t_k.
    pub wake: LatencyHistogram,
    /// command published − actual wake.
    pub compute: LatencyHistogram,
    /// command published − t_k.
    pub response: LatencyHistogram,
    /// t_k − sample time of the state used.
    pub state_age: LatencyHistogram,
}

/// Counters of one run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControllerCounters {
    /// Cycles run.
    pub cycles: u64,
    /// Cycles whose `response` exceeded the deadline.
    pub misses: u64,
    /// Releases never run because the loop woke too late.
    pub skipped_periods: u64,
    /// State samples received.
    pub states_received: u64,
    /// Cycles that found no new state since the previous cycle (the previous one was reused).
    pub stale_states: u64,
    /// Cycles in hold (no fresh state within `stale_after_periods`).
    pub held_cycles: u64,
    /// Lockstep: cycles that had to wait for their state.
    pub lockstep_waits: u64,
    /// Lockstep: releases at which the state of cycle k had not arrived within
    /// [`LOCKSTEP_WAIT_FRACTION`] of the deadline; the cycle ran at the next release instead,
    /// so that the emulated trajectory stays exact.
    pub lockstep_stalls: u64,
    /// Failed publishes (command or telemetry).
    pub publish_errors: u64,
    /// Commands published: one per cycle plus one hold per lockstep stall (what a complete
    /// recording of `command` holds).
    #[serde(default)]
    pub commands_published: u64,
    /// System-allocator calls made inside the loop's sends (included in the loop's total).
    /// iceoryx2 0.10 connects a subscriber that joined since the previous send inside that
    /// send (`Connection::new` in `port/details/sender.rs`: a few allocations and an `mmap`
    /// of the subscriber's segment), so a monitor joining a running stack costs the loop
    /// these; the ports are not `Send`, so that work cannot move to another thread.
    #[serde(default)]
    pub allocations_in_sends: u64,
    /// Rejected state samples by reason.
    pub rejected_states: RejectedStates,
    /// Switches to another state source (`finstack swap`).
    pub source_switches: u64,
    /// Cycles flagged NO_ACTUATION: no valve output acknowledged the recent commands.
    pub missing_actuation_cycles: u64,
    /// Receive errors on the `control` or `valve` topic (counted; the loop goes on).
    pub receive_errors: u64,
    /// Valve samples from a publisher that is not the fin's valve driver (never taken as an
    /// acknowledgement).
    #[serde(default)]
    pub foreign_valve_samples: u64,
    /// Swap requests refused (unknown or stale source, unknown command).
    pub refused_controls: u64,
    /// Operator commands from a publisher that is not an operator tool (never answered or
    /// applied).
    #[serde(default)]
    pub foreign_controls: u64,
    /// Cycles this controller instance skipped at its start because it resumed a run that
    /// an earlier instance began (`run-clock.json`), i.e. the cycle it resumed at.
    pub resumed_at_k: Option<u64>,
}

/// Runs one publish and adds the system-allocator calls it made on this thread to `count`
/// (two relaxed atomic loads; see [`ControllerCounters::allocations_in_sends`]).
pub(super) fn counting_allocations<R>(count: &mut u64, publish: impl FnOnce() -> R) -> R {
    let before = finstack_rt::alloc::rt_system_allocations();
    let result = publish();
    *count += finstack_rt::alloc::rt_system_allocations() - before;
    result
}

/// What `fin-controller` writes to `controller.json` after its last cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerReport {
    /// Scheduling and memory set-up actually obtained.
    pub rt: RtReport,
    /// Period, ns.
    pub period_ns: u64,
    /// Deadline, ns.
    pub deadline_ns: u64,
    /// Counters.
    pub counters: ControllerCounters,
    /// `wake`, `compute`, `response`, `state_age`, and the coordinated-omission-corrected
    /// `wake_co`, `response_co`.
    pub latency_ns: BTreeMap<String, LatencyFigures>,
    /// Cycles that missed the deadline (k, release, response).
    pub miss_events: Vec<Outlier>,
    /// Cycles after which releases were skipped (k, release, cycle end − release).
    pub skip_events: Vec<Outlier>,
    /// Outliers not kept because the logs were full.
    pub outliers_dropped: u64,
    /// Allocator activity inside the loop (`None` when `RtAllocator` is not installed).
    pub loop_allocations: Option<finstack_rt::alloc::RtAllocStats>,
    /// What identifying publishers that joined while the loop ran cost it (counted in
    /// `loop_allocations` too; see [`crate::origin`]).
    #[serde(default)]
    pub peer_lookups: SystemCalls,
    /// A controller that resumed a run: what each fin followed when it started, and why.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub resumed_following: Vec<FinResume>,
    /// Several fins: each fin's own counters, measures and misses (empty for one fin, whose
    /// figures are the loop's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fins: Vec<FinControllerReport>,
    /// Every live-parameter change applied, fin by fin, each fin's in the order applied.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub live_changes: Vec<LiveChange>,
    /// Changes not kept because a fin's log ([`super::PARAM_LOG_CAPACITY`]) was full.
    #[serde(default)]
    pub live_changes_dropped: u64,
}

/// One fin of a several-fin controller in `controller.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinControllerReport {
    /// Fin id.
    pub id: u32,
    /// The fin's counters (`cycles` are the cycles it ran, `misses` those whose command for
    /// it left after the deadline).
    pub counters: ControllerCounters,
    /// `compute` (the fin's step), `response` (release → the fin's command sent), `state_age`.
    pub latency_ns: BTreeMap<String, LatencyFigures>,
    /// Cycles whose command for this fin left after the deadline.
    pub miss_events: Vec<Outlier>,
    /// The source the fin follows at the end.
    pub following: Option<u32>,
}

/// What a fin of a resumed run followed when its controller started (`controller.json`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FinResume {
    /// Fin id.
    pub fin: u32,
    /// The source it follows, as its predecessor did (`None`: the predecessor had followed
    /// none yet; the fin takes its start-up choice).
    pub following: Option<u32>,
    /// Whether that source delivered a state before the first cycle; when it had not, the fin
    /// holds (u = 0) until it does or a swap picks another, and never falls back by itself.
    pub delivering: bool,
}
