//! The hard-real-time control loop of `fin-controller` (DESIGN.md §2–3).
//!
//! Each cycle k, released at the absolute time t_k = t_0 + k·period:
//! 1. take the newest state sample (drain the subscriber; no blocking, except in lockstep
//!    emulation, where it waits — bounded by half the deadline — for the state of cycle k);
//! 2. run one ADRC step ([`crate::model::cycle::control_cycle`]), or hold (u = 0, observer frozen)
//!    when no fresh state is available;
//! 3. loan → write → send the command and notify the valve driver;
//! 4. publish telemetry;
//! 5. record `wake`, `compute`, `response`, `state_age` into preallocated histograms, count
//!    misses and skipped periods.
//!
//! The cycle allocates nothing, takes no lock shared with non-real-time code, formats no log
//! line and does no file I/O: everything is created before the first release and reported
//! after the last one (`tests/no_alloc.rs` proves the allocation part).

use std::collections::BTreeMap;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::data::summary::RejectedStates;

use crate::config::{Config, PlantMode};
use crate::model::adrc::Adrc;
use crate::model::cycle::control_cycle;
use crate::model::cycle::TrajectoryRow;
use crate::model::fin_model::sample_time_s;
use crate::model::reference::Reference;
use crate::rt::latency::{LatencyFigures, LatencyHistogram, Outlier, OutlierLog};
use crate::rt::{now_ns, termination_requested, PeriodicClock, Release, RtReport};
use crate::wire::ipc::{Ipc, IpcError, PublisherId, TopicPublisher, TopicSample, TopicSubscriber};
use crate::wire::samples::{
    command_flags, control_commands, control_status, valve_flags, CommandSample, ControlReply, ControlSample,
    StateSample, TelemetrySample, ValveSample,
};

/// Outliers (misses, skips) kept by cycle number; more are only counted.
pub const OUTLIER_CAPACITY: usize = 4096;
/// State sources (plant emulators, hardware drivers) tracked at once.
pub const MAX_SOURCES: usize = 8;
/// A state stamped later than now plus this is "from the future" and rejected, ns.
pub const FUTURE_TOLERANCE_NS: u64 = 1_000_000;

/// Lockstep: how much of the deadline a cycle may wait for its state.
pub const LOCKSTEP_WAIT_FRACTION: f64 = 0.9;
/// `source_id` of the controller's samples.
pub const CONTROLLER_SOURCE_ID: u32 = 1;

/// The iceoryx2 node name of fin `fin_id`'s controller; at most one may be alive.
pub fn node_name(fin_id: u32) -> String {
    format!("fin-controller-{fin_id}")
}

/// The node name of a controller of the fins `ids` (consecutive, as `[fins]` gives them):
/// `fin-controller-<id>` for one fin, `fin-controller-<first>-<last>` for several.
pub fn node_name_of(ids: &[u32]) -> String {
    match ids {
        [] | [_] => node_name(ids.first().copied().unwrap_or(0)),
        [first, .., last] => format!("fin-controller-{first}-{last}"),
    }
}

/// Whether the node `name` is a controller that drives fin `fin` (see [`node_name_of`]).
///
/// ```
/// use finstack::stack::controller::{controls_fin, node_name_of};
/// assert!(controls_fin(&node_name_of(&[0, 1, 2, 3]), 3));
/// assert!(!controls_fin(&node_name_of(&[0, 1, 2, 3]), 4));
/// assert!(controls_fin("fin-controller-7", 7) && !controls_fin("fin-controller-7", 1));
/// assert!(!controls_fin("fin-valve", 0));
/// ```
pub fn controls_fin(name: &str, fin: u32) -> bool {
    let Some(ids) = name.strip_prefix("fin-controller-") else { return false };
    let mut parts = ids.splitn(2, '-').map(str::parse::<u32>);
    match (parts.next(), parts.next()) {
        (Some(Ok(a)), None) => a == fin,
        (Some(Ok(a)), Some(Ok(b))) => (a..=b).contains(&fin),
        _ => false,
    }
}

/// Publishers whose owner was looked up (a new publisher is looked up once).
pub const KNOWN_PUBLISHERS: usize = 8;

/// The publishers of one of a fin's topics seen so far, and whether each is the fin's own
/// controller: the valve driver takes commands, and the logger trajectory rows, from that
/// controller only (a stranger's samples are counted, and recorded as what they are).
#[derive(Debug)]
pub struct FinControllerPublishers {
    fin: u32,
    known: [Option<(PublisherId, bool)>; KNOWN_PUBLISHERS],
    next: usize,
}

impl FinControllerPublishers {
    /// Nothing known yet, for `fin`.
    pub fn new(fin: u32) -> Self {
        Self { fin, known: [None; KNOWN_PUBLISHERS], next: 0 }
    }

    /// Whether publisher `id` of `sub`'s topic belongs to the fin's controller (a node that
    /// [`controls_fin`]). A publisher seen for the first time is looked up in iceoryx2's
    /// registry (a peer change, like a restart or a stranger joining — not a per-cycle cost);
    /// the answer is remembered.
    pub fn is_controller<T: TopicSample>(&mut self, id: PublisherId, sub: &TopicSubscriber<T>) -> bool {
        if let Some((_, ok)) = self.known.iter().flatten().find(|(p, _)| *p == id) {
            return *ok;
        }
        // A publisher already gone is remembered as foreign too: its queued samples must not
        // cost one registry look-up each.
        let ok = sub.publisher_node_name(&id).is_some_and(|name| controls_fin(&name, self.fin));
        self.known[self.next % KNOWN_PUBLISHERS] = Some((id, ok));
        self.next += 1;
        ok
    }
}

/// The controller's ports.
#[derive(Debug)]
pub struct ControllerPorts {
    /// `fin/<id>/state`, newest wins.
    pub state: TopicSubscriber<StateSample>,
    /// `fin/<id>/command`.
    pub command: TopicPublisher<CommandSample>,
    /// `fin/<id>/telemetry`.
    pub telemetry: TopicPublisher<TelemetrySample>,
    /// `fin/<id>/valve`: what the valve driver applied (to notice a silent driver).
    pub valve: TopicSubscriber<ValveSample>,
    /// `fin/<id>/control`: operator commands (`finstack swap`).
    pub control: TopicSubscriber<ControlSample>,
    /// `fin/<id>/control_reply`: what the controller did with each operator command.
    pub control_reply: TopicPublisher<ControlReply>,
}

impl ControllerPorts {
    /// Opens the ports on `ipc`'s fin.
    pub fn open(ipc: &Ipc) -> Result<Self, IpcError> {
        Self::open_fin(ipc, ipc.fin_id())
    }

    /// Opens the ports of fin `id` on `ipc`'s node. Only `state` has a listener (a lockstep
    /// cycle waits on it); `valve` and `control` are drained at each release, never waited
    /// on, so their producers' notifications never queue up for this process.
    pub fn open_fin(ipc: &Ipc, id: u32) -> Result<Self, IpcError> {
        Ok(Self {
            state: ipc.subscriber_at::<StateSample>(id, 16)?,
            command: ipc.publisher_at::<CommandSample>(id)?,
            telemetry: ipc.publisher_at::<TelemetrySample>(id)?,
            valve: ipc.quiet_subscriber_at::<ValveSample>(id, 16)?,
            control: ipc.quiet_subscriber_at::<ControlSample>(id, 4)?,
            control_reply: ipc.publisher_at::<ControlReply>(id)?,
        })
    }
}

/// The newest accepted state of one source.
#[derive(Debug, Clone, Copy)]
struct SourceSlot {
    source_id: u32,
    publisher: PublisherId,
    last_seq: u64,
    latest: StateSample,
}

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
    /// Swap requests refused (unknown or stale source, unknown command).
    pub refused_controls: u64,
    /// Cycles this controller instance skipped at its start because it resumed a run that
    /// an earlier instance began (`run-clock.json`), i.e. the cycle it resumed at.
    pub resumed_at_k: Option<u64>,
}

/// Runs one publish and adds the system-allocator calls it made on this thread to `count`
/// (two relaxed atomic loads; see [`ControllerCounters::allocations_in_sends`]).
fn counting_allocations<R>(count: &mut u64, publish: impl FnOnce() -> R) -> R {
    let before = crate::rt::alloc::rt_system_allocations();
    let result = publish();
    *count += crate::rt::alloc::rt_system_allocations() - before;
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
    pub loop_allocations: Option<crate::rt::alloc::RtAllocStats>,
    /// Several fins: each fin's own counters, measures and misses (empty for one fin, whose
    /// figures are the loop's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fins: Vec<FinControllerReport>,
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

/// The loop's fixed settings, derived from the config once (never changed by a cycle).
#[derive(Debug, Clone, Copy)]
struct LoopSettings {
    period_s: f64,
    period_ns: u64,
    deadline_ns: u64,
    last_k: u64,
    lockstep: bool,
    stale_after_ns: u64,
    stale_after_periods: u64,
    max_abs_y_mm: f64,
}

/// What the loop does with the next fresh state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Normal ADRC steps.
    Tracking,
    /// No fresh state (the source is gone or silent): u = 0, observer frozen. On the next
    /// fresh state ẑ1 is re-seeded to y (ẑ2 kept), so control resumes without a kick.
    Holding,
    /// A new source was switched to, or the run resumed after a controller restart: the next
    /// fresh state re-seeds ẑ1 to y. Unlike `Holding`, a lockstep cycle still waits for it.
    Reseed,
}

/// The run's clock, shared by every controller instance of one run: written to
/// `run-clock.json` in the run directory by the first instance, read by a restarted one, so
/// that it resumes with the same reference time, cycle index and end instead of starting
/// again at t = 0. Removed when the last cycle has run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunEpoch {
    /// t_0, CLOCK_MONOTONIC ns.
    pub t0_ns: u64,
    /// Period, ns.
    pub period_ns: u64,
    /// Index of the last cycle.
    pub last_k: u64,
}

/// The file of [`RunEpoch`] in the run directory.
pub const RUN_CLOCK_FILE: &str = "run-clock.json";

impl RunEpoch {
    /// The epoch of a run still going on in `dir` with this config's timing, if any: its end
    /// lies in the future (CLOCK_MONOTONIC is per boot, so a file from before a reboot or of a
    /// finished run never matches).
    pub fn resume(dir: &std::path::Path, cfg: &Config) -> Option<RunEpoch> {
        let text = std::fs::read_to_string(dir.join(RUN_CLOCK_FILE)).ok()?;
        let e: RunEpoch = serde_json::from_str(&text).ok()?;
        let same = e.period_ns == cfg.loop_.period_ns() && e.last_k == cfg.loop_.last_k();
        (same && e.end_ns() > now_ns() + e.period_ns && e.t0_ns <= now_ns()).then_some(e)
    }

    /// A new run starting at `t0_ns`, written to `dir`.
    pub fn begin(dir: &std::path::Path, cfg: &Config, t0_ns: u64) -> std::io::Result<RunEpoch> {
        let e = RunEpoch { t0_ns, period_ns: cfg.loop_.period_ns(), last_k: cfg.loop_.last_k() };
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join(RUN_CLOCK_FILE), serde_json::to_string(&e).map_err(std::io::Error::other)?)?;
        Ok(e)
    }

    /// Removes the file: the run is over.
    pub fn finish(dir: &std::path::Path) {
        let _ = std::fs::remove_file(dir.join(RUN_CLOCK_FILE));
    }

    /// The release time of the last cycle, ns.
    pub fn end_ns(&self) -> u64 {
        self.t0_ns + self.last_k * self.period_ns
    }

    /// The first release index whose time is at least one period after `now_ns`.
    pub fn next_index_after(&self, now_ns: u64) -> u64 {
        (now_ns.saturating_sub(self.t0_ns) / self.period_ns) + 2
    }
}

/// One fin inside the control loop: its controller, reference, ports, state sources, mode,
/// counters and histograms. The loop runs every fin's step at each release; the fins never
/// interact, so a dead source on one fin holds that fin only.
#[derive(Debug)]
struct FinLoop {
    id: u32,
    settings: LoopSettings,
    ctl: Adrc,
    reference: Reference,
    ports: ControllerPorts,
    /// `compute` (this fin's step start → its command sent), `response` (release → its
    /// command sent), `state_age`; `wake` stays empty (a release is the loop's).
    hist: ControllerHistograms,
    miss_events: OutlierLog,
    counters: ControllerCounters,
    newest: Option<StateSample>,
    sources: [Option<SourceSlot>; MAX_SOURCES],
    followed: Option<u32>,
    /// The source to follow first (`--follow`); `None`: the first that delivers.
    initial_source: Option<u32>,
    last_ack_ns: Option<u64>,
    started_ns: u64,
    last_used_seq: Option<u64>,
    consecutive_stalls: u64,
    mode: Mode,
    /// A switch happened and its SOURCE_SWITCH flag is still to be published on the next
    /// cycle's command (a lockstep stall may lie in between).
    switch_unannounced: bool,
    /// A command was sent at this release and its event is still to be notified.
    sent: bool,
    command_seq: u64,
    reply_seq: u64,
    k: u64,
    done: bool,
}

/// What one fin's step at a release produced.
#[derive(Debug, Clone, Copy)]
enum FinStep {
    /// A cycle ran: its command left at `publish_ns`; the telemetry is sent after every fin's
    /// command has been notified.
    Ran { publish_ns: u64, telemetry: TelemetrySample },
    /// Lockstep: the fin's state was late; a hold went out and the cycle runs at the next
    /// release.
    Stalled,
    /// The fin has run its last cycle.
    Done,
}

/// The control loop: one absolute-time clock and, at each release, one step per fin — the
/// fins of `[fins]` (one for a per-fin process). Every fin's command is sent before any is
/// notified, so the valve driver wakes once per release for all of them.
#[derive(Debug)]
pub struct ControllerLoop {
    settings: LoopSettings,
    fins: Vec<FinLoop>,
    /// The loop's own measures: `wake`, `compute` (wake → the last fin's command sent),
    /// `response` (release → the last fin's command sent), `state_age` (every fin's).
    hist: ControllerHistograms,
    miss_events: OutlierLog,
    skip_events: OutlierLog,
    /// Releases run (`cycles`), misses of the last command, skipped periods, resume point.
    counters: ControllerCounters,
    /// Each fin's step result at the current release (allocated once).
    steps: Vec<FinStep>,
    clock: Option<PeriodicClock>,
    done: bool,
}

impl FinLoop {
    fn new(cfg: &Config, settings: LoopSettings, id: u32, ports: ControllerPorts) -> Self {
        Self {
            id,
            settings,
            ctl: Adrc::new(&cfg.controller, cfg.loop_.period_s),
            reference: Reference::new(&cfg.fin_reference(id)),
            ports,
            hist: ControllerHistograms::default(),
            miss_events: OutlierLog::with_capacity(OUTLIER_CAPACITY),
            counters: ControllerCounters::default(),
            newest: None,
            sources: [None; MAX_SOURCES],
            followed: None,
            initial_source: None,
            last_ack_ns: None,
            started_ns: 0,
            last_used_seq: None,
            consecutive_stalls: 0,
            mode: Mode::Tracking,
            switch_unannounced: false,
            sent: false,
            command_seq: 0,
            reply_seq: 0,
            k: 0,
            done: false,
        }
    }

    /// Takes every pending state sample: validates it, keeps the newest per source, and
    /// makes the followed source's newest the state of this cycle. Never allocates.
    fn drain_states(&mut self) -> Result<(), IpcError> {
        let now = now_ns();
        let (max_abs_y, sources, rejected) =
            (self.settings.max_abs_y_mm, &mut self.sources, &mut self.counters.rejected_states);
        let n = self
            .ports
            .state
            .drain_with_origin(|publisher, s| accept_state(sources, rejected, max_abs_y, now, publisher, s))?;
        self.counters.states_received += n as u64;
        if self.followed.is_none() {
            // Follow the initial source once it delivers, else the first that delivered.
            let initial = self.initial_source;
            self.followed = self
                .sources
                .iter()
                .flatten()
                .find(|slot| initial.is_none_or(|id| slot.source_id == id))
                .map(|slot| slot.source_id);
        }
        if let Some(id) = self.followed {
            if let Some(slot) = self.sources.iter().flatten().find(|slot| slot.source_id == id) {
                self.newest = Some(slot.latest);
            }
        }
        Ok(())
    }

    /// Answers the pending operator commands at the cycle boundary of cycle `k`: a switch to
    /// a source that is delivering valid, fresh states happens now; any other request is
    /// refused and the loop keeps following its source. Every request gets a reply. A receive
    /// error is counted and the loop goes on.
    fn apply_control(&mut self, k: u64, release_ns: u64) {
        let mut requests = [ControlSample::default(); 4];
        let mut n = 0;
        let drained = self.ports.control.drain(|c| {
            requests[n % requests.len()] = c;
            n += 1;
        });
        self.counters.receive_errors += u64::from(drained.is_err());
        for c in requests.iter().take(n.min(requests.len())) {
            let (status, age_ns) = self.follow_request(c, k, release_ns);
            self.counters.refused_controls +=
                u64::from(!matches!(status, control_status::SWITCHED | control_status::ALREADY_FOLLOWING));
            let reply = ControlReply {
                seq: self.reply_seq,
                request_id: c.request_id,
                k,
                age_ns,
                command: c.command,
                source_id: c.source_id,
                status,
                following: self.followed.unwrap_or(0),
            };
            self.reply_seq += 1;
            let sent = counting_allocations(&mut self.counters.allocations_in_sends, || {
                self.ports.control_reply.publish(reply)
            });
            self.counters.publish_errors += u64::from(sent.is_err());
        }
    }

    /// Decides one request: its status and the requested source's state age.
    fn follow_request(&mut self, c: &ControlSample, k: u64, release_ns: u64) -> (u32, u64) {
        if c.command != control_commands::FOLLOW_SOURCE {
            return (control_status::UNKNOWN_COMMAND, u64::MAX);
        }
        let Some(slot) = self.sources.iter().flatten().find(|slot| slot.source_id == c.source_id) else {
            return (control_status::UNKNOWN_SOURCE, u64::MAX);
        };
        let latest = slot.latest;
        let age_ns = release_ns.saturating_sub(latest.sample_time_ns);
        if Some(c.source_id) == self.followed {
            return (control_status::ALREADY_FOLLOWING, age_ns);
        }
        // Lockstep time is emulated: a source is live when its newest state is for one of
        // the last stale_after_periods cycles. In freerun it is the measurement's age.
        let fresh = if self.settings.lockstep {
            latest.k + self.settings.stale_after_periods >= k
        } else {
            age_ns <= self.settings.stale_after_ns
        };
        if !fresh {
            return (control_status::STALE_SOURCE, age_ns);
        }
        self.followed = Some(c.source_id);
        self.newest = Some(latest);
        self.counters.source_switches += 1;
        self.mode = Mode::Reseed;
        self.switch_unannounced = true;
        (control_status::SWITCHED, age_ns)
    }

    /// Whether the valve driver acknowledged a command within `stale_after_periods`. A
    /// receive error is counted and the loop goes on.
    fn actuation_missing(&mut self, release_ns: u64) -> bool {
        let mut ack = self.last_ack_ns;
        let drained = self.ports.valve.drain(|v| {
            if v.flags & valve_flags::FROM_COMMAND != 0 {
                ack = Some(v.applied_ns);
            }
        });
        self.counters.receive_errors += u64::from(drained.is_err());
        self.last_ack_ns = ack;
        let since = ack.unwrap_or(self.started_ns);
        release_ns.saturating_sub(since) > self.settings.stale_after_ns + self.settings.period_ns
    }

    /// In lockstep, waits for the state of cycle `k` until `limit_ns`; returns whether it
    /// arrived.
    fn wait_for_lockstep_state(&mut self, k: u64, limit_ns: u64) -> Result<bool, IpcError> {
        let mut waited = false;
        while self.newest.is_none_or(|s| s.k < k) {
            let now = now_ns();
            if now >= limit_ns || termination_requested() {
                break;
            }
            waited = true;
            self.ports.state.wait(Duration::from_nanos(limit_ns - now))?;
            self.drain_states()?;
        }
        self.counters.lockstep_waits += u64::from(waited);
        Ok(self.newest.is_some_and(|s| s.k >= k))
    }

    /// The control decision of cycle k: a normal ADRC step on a fresh state, or hold.
    fn compute(
        &mut self,
        k: u64,
        rel: &Release,
        lockstep_arrived: Option<bool>,
    ) -> (TrajectoryRow, u32, Option<StateSample>) {
        let mut flags = if rel.skipped_before > 0 { command_flags::AFTER_SKIP } else { 0 };
        let state = self.newest;
        let reused = state.is_some() && state.map(|s| s.seq) == self.last_used_seq;
        if reused {
            self.counters.stale_states += 1;
            flags |= command_flags::STALE_STATE;
        }
        // Lockstep time is emulated: the state is fresh when the one for cycle k arrived.
        // In freerun it is the wall-clock age of the measurement.
        let fresh = state.filter(|s| match lockstep_arrived {
            Some(arrived) => arrived,
            None => rel.release_ns.saturating_sub(s.sample_time_ns) <= self.settings.stale_after_ns,
        });
        match fresh {
            Some(s) => {
                if self.mode != Mode::Tracking {
                    // Resume without a kick: ẑ1 = y, ẑ2 kept from before the outage.
                    let z2 = self.ctl.eso().z2_hat();
                    self.ctl.eso_mut().set_estimates(s.y_mm, z2);
                    self.mode = Mode::Tracking;
                }
                self.last_used_seq = Some(s.seq);
                (control_cycle(&mut self.ctl, &self.reference, k, self.settings.period_s, s.y_mm), flags, Some(s))
            }
            None => {
                self.mode = Mode::Holding;
                self.counters.held_cycles += 1;
                let z_d_mm = self.reference.at_sample(k, self.settings.period_s);
                let y = state.map_or(f64::NAN, |s| s.y_mm);
                let row = TrajectoryRow {
                    k,
                    t_s: sample_time_s(k, self.settings.period_s),
                    z_d_mm,
                    y_mm: y,
                    z1_hat_mm: self.ctl.eso().z1_hat_mm(),
                    z2_hat: self.ctl.eso().z2_hat(),
                    u_v: 0.0,
                    r_mm: z_d_mm - y,
                };
                (row, flags | command_flags::HOLD, state)
            }
        }
    }

    /// This fin's step at release `rel`: take its state, one ADRC step (or hold), send its
    /// command (not yet notified) and record. `started_ns` is when the step began.
    fn step(&mut self, rel: &Release, skipped_periods: u64) -> Result<FinStep, IpcError> {
        if self.done {
            return Ok(FinStep::Done);
        }
        let started_ns = now_ns();
        self.drain_states()?;
        // Lockstep emulation: the cycle index is the emulated sample index, one per cycle run.
        // Freerun (hardware time): it is the release index, so skips leave gaps.
        let k = if self.settings.lockstep { self.k } else { rel.index };
        self.apply_control(k, rel.release_ns);
        let mut lockstep_arrived = None;
        if self.settings.lockstep {
            // While holding, do not wait: the plant is gone until a state shows up by itself.
            let wait_ns = if self.mode == Mode::Holding {
                0
            } else {
                (self.settings.deadline_ns as f64 * LOCKSTEP_WAIT_FRACTION) as u64
            };
            let arrived = self.wait_for_lockstep_state(k, rel.release_ns + wait_ns)?;
            if arrived {
                self.consecutive_stalls = 0;
            } else {
                self.consecutive_stalls += 1;
                if self.consecutive_stalls < self.settings.stale_after_periods {
                    // The emulated plant is late (a host stall): run cycle k at the next
                    // release rather than on an old state, so the trajectory stays exact; the
                    // valves get a hold command meanwhile. From stale_after_periods on it is
                    // a fault: hold.
                    self.counters.lockstep_stalls += 1;
                    self.send_command(k, rel, 0.0, u64::MAX, command_flags::HOLD | command_flags::LOCKSTEP_STALL);
                    return Ok(FinStep::Stalled);
                }
            }
            lockstep_arrived = Some(arrived);
        }
        let (row, flags, state) = self.compute(k, rel, lockstep_arrived);
        let last = k >= self.settings.last_k;
        let no_actuation = self.actuation_missing(rel.release_ns);
        self.counters.missing_actuation_cycles += u64::from(no_actuation);
        let switched = std::mem::take(&mut self.switch_unannounced);
        let flags = flags
            | if last { command_flags::LAST } else { 0 }
            | if switched { command_flags::SOURCE_SWITCH } else { 0 }
            | if no_actuation { command_flags::NO_ACTUATION } else { 0 };
        let seq = self.counters.cycles;
        let state_seq = state.map_or(u64::MAX, |s| s.seq);
        let publish_ns = self.send_command(k, rel, row.u_v, state_seq, flags);

        let response = publish_ns - rel.release_ns;
        let missed = response > self.settings.deadline_ns;
        self.hist.compute.record(publish_ns - started_ns);
        self.hist.response.record(response);
        if let Some(s) = state {
            self.hist.state_age.record(rel.release_ns.saturating_sub(s.sample_time_ns));
        }
        if missed {
            self.counters.misses += 1;
            self.miss_events.push(Outlier { k, release_ns: rel.release_ns, value_ns: response });
        }
        let telemetry = TelemetrySample {
            seq,
            k,
            release_index: rel.index,
            release_ns: rel.release_ns,
            wake_ns: rel.wake_ns,
            publish_ns,
            state_seq,
            state_sample_ns: state.map_or(0, |s| s.sample_time_ns),
            t_s: row.t_s,
            z_d_mm: row.z_d_mm,
            y_mm: row.y_mm,
            z1_hat_mm: row.z1_hat_mm,
            z2_hat: row.z2_hat,
            u_v: row.u_v,
            r_mm: row.r_mm,
            skipped_periods,
            misses: self.counters.misses,
            source_id: CONTROLLER_SOURCE_ID,
            state_source_id: state.map_or(0, |s| s.source_id),
            flags: flags | if missed { command_flags::DEADLINE_MISS } else { 0 },
            reserved: 0,
        };
        self.counters.cycles += 1;
        self.k = k + 1;
        self.done = last;
        Ok(FinStep::Ran { publish_ns, telemetry })
    }

    /// Loans, writes and sends one command (its event is notified once every fin has sent);
    /// returns when the send returned. A failed send is counted, not fatal.
    fn send_command(&mut self, k: u64, rel: &Release, u_v: f64, state_seq: u64, flags: u32) -> u64 {
        let command = CommandSample {
            seq: self.command_seq,
            k,
            release_ns: rel.release_ns,
            written_ns: now_ns(),
            state_seq,
            u_v,
            source_id: CONTROLLER_SOURCE_ID,
            flags,
        };
        let sent = counting_allocations(&mut self.counters.allocations_in_sends, || self.ports.command.send(command));
        let publish_ns = now_ns();
        self.command_seq += 1;
        self.sent = true;
        self.counters.commands_published += u64::from(sent.is_ok());
        self.counters.publish_errors += u64::from(sent.is_err());
        publish_ns
    }

    /// Wakes the valve driver for the command sent at this release, if one was.
    fn notify_command(&mut self) {
        if std::mem::take(&mut self.sent) {
            let woke = counting_allocations(&mut self.counters.allocations_in_sends, || self.ports.command.notify());
            self.counters.publish_errors += u64::from(woke.is_err());
        }
    }

    /// Sends a cycle's telemetry, without an event: the logger and `finstack top` drain on
    /// timers of their own, and a notification would cost the cycle a cross-core wake-up.
    fn send_telemetry(&mut self, telemetry: TelemetrySample) {
        let sent =
            counting_allocations(&mut self.counters.allocations_in_sends, || self.ports.telemetry.send(telemetry));
        self.counters.publish_errors += u64::from(sent.is_err());
    }

    fn report(&self) -> FinControllerReport {
        let mut latency_ns = BTreeMap::new();
        for (name, h) in
            [("compute", &self.hist.compute), ("response", &self.hist.response), ("state_age", &self.hist.state_age)]
        {
            latency_ns.insert(name.to_string(), h.figures());
        }
        FinControllerReport {
            id: self.id,
            counters: self.counters,
            latency_ns,
            miss_events: self.miss_events.events().to_vec(),
            following: self.followed,
        }
    }
}

impl ControllerLoop {
    /// A loop for the one fin of `ports` (`cfg`'s `[fin] id`); allocates everything it will
    /// ever need.
    pub fn new(cfg: &Config, ports: ControllerPorts) -> Self {
        Self::for_fins(cfg, vec![(cfg.fin.id, ports)])
    }

    /// A loop for every fin of `cfg` (`Config::fin_ids`), opening their ports on `ipc`.
    pub fn open(cfg: &Config, ipc: &Ipc) -> Result<Self, IpcError> {
        let ports = cfg
            .fin_ids()
            .into_iter()
            .map(|id| Ok((id, ControllerPorts::open_fin(ipc, id)?)))
            .collect::<Result<Vec<_>, IpcError>>()?;
        Ok(Self::for_fins(cfg, ports))
    }

    /// A loop for the fins `(id, ports)`, in that order.
    pub fn for_fins(cfg: &Config, fins: Vec<(u32, ControllerPorts)>) -> Self {
        let period_ns = cfg.loop_.period_ns();
        let settings = LoopSettings {
            period_s: cfg.loop_.period_s,
            period_ns,
            deadline_ns: cfg.loop_.deadline_ns(),
            last_k: cfg.loop_.last_k(),
            lockstep: cfg.plant.mode == PlantMode::Lockstep,
            stale_after_ns: u64::from(cfg.controller.stale_after_periods) * period_ns,
            stale_after_periods: u64::from(cfg.controller.stale_after_periods),
            max_abs_y_mm: cfg.controller.max_abs_y_mm,
        };
        let fins: Vec<FinLoop> = fins.into_iter().map(|(id, ports)| FinLoop::new(cfg, settings, id, ports)).collect();
        Self {
            settings,
            steps: vec![FinStep::Done; fins.len()],
            fins,
            hist: ControllerHistograms::default(),
            miss_events: OutlierLog::with_capacity(OUTLIER_CAPACITY),
            skip_events: OutlierLog::with_capacity(OUTLIER_CAPACITY),
            counters: ControllerCounters::default(),
            clock: None,
            done: false,
        }
    }

    /// The fins this loop drives, in step order.
    pub fn fin_ids(&self) -> Vec<u32> {
        self.fins.iter().map(|f| f.id).collect()
    }

    /// Follow `source` from the start (and wait for it) on every fin, instead of the first
    /// source that delivers a valid state; `None` restores that default.
    pub fn set_initial_source(&mut self, source: Option<u32>) {
        self.fins.iter_mut().for_each(|f| f.initial_source = source);
    }

    /// Waits (up to `timeout` in all) for the first state sample of every fin; returns the
    /// fins that had none.
    pub fn wait_for_first_states(&mut self, timeout: Duration) -> Result<Vec<u32>, IpcError> {
        let end = now_ns() + timeout.as_nanos() as u64;
        for fin in &mut self.fins {
            loop {
                fin.drain_states()?;
                let now = now_ns();
                if fin.newest.is_some() || now >= end || termination_requested() {
                    break;
                }
                fin.ports.state.wait(Duration::from_nanos((end - now).min(50_000_000)))?;
            }
        }
        Ok(self.fins.iter().filter(|f| f.newest.is_none()).map(|f| f.id).collect())
    }

    /// Waits (up to `timeout`) for the first state sample of every fin; returns whether each
    /// had one.
    pub fn wait_for_first_state(&mut self, timeout: Duration) -> Result<bool, IpcError> {
        Ok(self.wait_for_first_states(timeout)?.is_empty())
    }

    /// Sets the first release t_0.
    pub fn start(&mut self, t0_ns: u64) {
        self.fins.iter_mut().for_each(|f| f.started_ns = t0_ns);
        self.clock = Some(PeriodicClock::new(t0_ns, self.settings.period_ns));
    }

    /// Starts in the run `epoch`: at its first release when it has not begun yet, otherwise
    /// (a restarted controller) at the next release to come, with the same reference time
    /// and end. A resumed lockstep fin continues at the cycle of its plant's newest state.
    pub fn start_in(&mut self, epoch: &RunEpoch) {
        let now = now_ns();
        if epoch.t0_ns > now {
            return self.start(epoch.t0_ns);
        }
        let next = epoch.next_index_after(now);
        let started_ns = epoch.t0_ns + next * epoch.period_ns;
        self.clock = Some(PeriodicClock::starting_at(epoch.t0_ns, epoch.period_ns, next));
        self.counters.resumed_at_k = Some(next);
        let lockstep = self.settings.lockstep;
        for f in &mut self.fins {
            f.started_ns = started_ns;
            f.k = if lockstep { f.newest.map_or(next, |s| s.k) } else { next };
            f.counters.resumed_at_k = Some(f.k);
            f.mode = Mode::Reseed;
        }
    }

    /// Whether every fin has run its last cycle (k = round(duration/period)).
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The counters so far: the loop's releases, misses and skips, and the sum of its fins'
    /// other counters.
    pub fn counters(&self) -> ControllerCounters {
        let mut c = ControllerCounters::default();
        for f in &self.fins {
            let x = &f.counters;
            c.states_received += x.states_received;
            c.stale_states += x.stale_states;
            c.held_cycles += x.held_cycles;
            c.lockstep_waits += x.lockstep_waits;
            c.lockstep_stalls += x.lockstep_stalls;
            c.publish_errors += x.publish_errors;
            c.commands_published += x.commands_published;
            c.allocations_in_sends += x.allocations_in_sends;
            c.rejected_states.add(&x.rejected_states);
            c.source_switches += x.source_switches;
            c.missing_actuation_cycles += x.missing_actuation_cycles;
            c.receive_errors += x.receive_errors;
            c.refused_controls += x.refused_controls;
        }
        c.cycles = self.counters.cycles;
        c.misses = self.counters.misses;
        c.skipped_periods = self.counters.skipped_periods;
        c.resumed_at_k = match self.fins.as_slice() {
            [one] => one.counters.resumed_at_k,
            _ => self.counters.resumed_at_k,
        };
        c
    }

    /// The loop's histograms so far.
    pub fn histograms(&self) -> &ControllerHistograms {
        &self.hist
    }

    /// Runs cycles until the last one, or until SIGINT/SIGTERM.
    pub fn run(&mut self) -> Result<(), IpcError> {
        while !self.done && !termination_requested() {
            self.run_cycle()?;
        }
        Ok(())
    }

    /// Sleeps until the next release and runs one cycle.
    pub fn run_cycle(&mut self) -> Result<(), IpcError> {
        let rel = self.clock.as_mut().expect("start() before run_cycle()").wait();
        if termination_requested() {
            return Ok(());
        }
        self.run_released(rel)
    }

    /// The body of one cycle for a release that has already happened: every fin's step
    /// (state, ADRC step, command sent), then every command notified, then every fin's
    /// telemetry, then the loop's measures. `run_cycle` is `wait` + this; the criterion bench
    /// times this alone.
    pub fn run_released(&mut self, rel: Release) -> Result<(), IpcError> {
        // Fault rehearsal: a stall of the stack's own, asked for by `--fault stall:…`.
        let stall_ns = crate::rt::take_stall_request_ns();
        if stall_ns > 0 {
            crate::rt::burn_until_ns(now_ns() + stall_ns);
        }
        let skipped = self.counters.skipped_periods;
        // The cycle index of this release: the emulated sample index of the first fin in
        // lockstep, the release index in freerun.
        let cycle_k = match self.fins.first() {
            Some(f) if self.settings.lockstep => f.k,
            _ => rel.index,
        };
        for (fin, step) in self.fins.iter_mut().zip(self.steps.iter_mut()) {
            *step = fin.step(&rel, skipped)?;
        }
        self.fins.iter_mut().for_each(FinLoop::notify_command);
        let mut last_publish_ns = None;
        for (fin, step) in self.fins.iter_mut().zip(self.steps.iter()) {
            if let FinStep::Ran { publish_ns, telemetry } = *step {
                fin.send_telemetry(telemetry);
                last_publish_ns = last_publish_ns.max(Some(publish_ns));
                if telemetry.state_sample_ns != 0 {
                    self.hist.state_age.record(rel.release_ns.saturating_sub(telemetry.state_sample_ns));
                }
            }
        }
        if let Some(publish_ns) = last_publish_ns {
            let response = publish_ns - rel.release_ns;
            self.hist.wake.record(rel.wake_ns - rel.release_ns);
            self.hist.compute.record(publish_ns - rel.wake_ns);
            self.hist.response.record(response);
            if response > self.settings.deadline_ns {
                self.counters.misses += 1;
                self.miss_events.push(Outlier { k: cycle_k, release_ns: rel.release_ns, value_ns: response });
            }
            self.counters.cycles += 1;
        }
        self.done = self.fins.iter().all(|f| f.done);
        self.finish_cycle(cycle_k, &rel);
        Ok(())
    }

    /// Ends the cycle `k` released at `rel`: the next release is the first still to come;
    /// the ones in between are skipped, counted and logged.
    fn finish_cycle(&mut self, k: u64, rel: &Release) {
        let end_ns = now_ns();
        let skipped = self.clock.as_mut().expect("started").finish(end_ns);
        if skipped > 0 {
            self.counters.skipped_periods += skipped;
            self.skip_events.push(Outlier { k, release_ns: rel.release_ns, value_ns: end_ns - rel.release_ns });
        }
    }

    /// The report of the run so far.
    pub fn report(&self, rt: RtReport, loop_allocations: Option<crate::rt::alloc::RtAllocStats>) -> ControllerReport {
        let mut latency_ns = BTreeMap::new();
        for (name, h) in self.named_histograms() {
            latency_ns.insert(name.to_string(), h.figures());
        }
        let fins = if self.fins.len() > 1 { self.fins.iter().map(FinLoop::report).collect() } else { Vec::new() };
        ControllerReport {
            rt,
            period_ns: self.settings.period_ns,
            deadline_ns: self.settings.deadline_ns,
            counters: self.counters(),
            latency_ns,
            miss_events: self.miss_events.events().to_vec(),
            skip_events: self.skip_events.events().to_vec(),
            outliers_dropped: self.miss_events.dropped() + self.skip_events.dropped(),
            loop_allocations,
            fins,
        }
    }

    /// The measures with their names, plus the coordinated-omission-corrected variants.
    pub fn named_histograms(&self) -> Vec<(&'static str, LatencyHistogram)> {
        let p = self.settings.period_ns;
        vec![
            ("wake", self.hist.wake.clone()),
            ("compute", self.hist.compute.clone()),
            ("response", self.hist.response.clone()),
            ("state_age", self.hist.state_age.clone()),
            ("wake_co", self.hist.wake.corrected(p)),
            ("response_co", self.hist.response.corrected(p)),
        ]
    }
}

/// Validates one state sample and, when good, stores it as its source's newest.
fn accept_state(
    sources: &mut [Option<SourceSlot>; MAX_SOURCES],
    rejected: &mut RejectedStates,
    max_abs_y_mm: f64,
    now_ns: u64,
    publisher: PublisherId,
    s: StateSample,
) {
    if !s.y_mm.is_finite() {
        rejected.non_finite += 1;
        return;
    }
    if s.y_mm.abs() > max_abs_y_mm {
        rejected.out_of_range += 1;
        return;
    }
    if s.sample_time_ns > now_ns + FUTURE_TOLERANCE_NS {
        rejected.from_future += 1;
        return;
    }
    let fresh = SourceSlot { source_id: s.source_id, publisher, last_seq: s.seq, latest: s };
    if let Some(slot) = sources.iter_mut().flatten().find(|slot| slot.source_id == s.source_id) {
        // The same producer must count up; a new producer (a restarted driver) starts afresh.
        if slot.publisher == publisher && s.seq <= slot.last_seq {
            rejected.sequence_backwards += 1;
            return;
        }
        *slot = fresh;
    } else if let Some(free) = sources.iter_mut().find(|slot| slot.is_none()) {
        *free = Some(fresh);
    } else {
        rejected.too_many_sources += 1;
    }
}
