//! The hard-real-time control loop of `fin-controller` (DESIGN.md §2–3).
//!
//! Each cycle k, released at the absolute time t_k = t_0 + k·period:
//! 1. take the newest state sample (drain the subscriber; no blocking, except in lockstep
//!    emulation, where it waits — bounded by half the deadline — for the state of cycle k);
//! 2. run one ADRC step ([`finstack_model::cycle::control_cycle`]), or hold (u = 0, observer frozen)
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
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use finstack_data::run_state::{FollowedShare, FollowedSources, RunEpoch};
use finstack_data::summary::RejectedStates;

use crate::origin::{Origins, Sender};
use finstack_config::{Config, PlantMode};
use finstack_model::adrc::Adrc;
use finstack_model::cycle::control_cycle;
use finstack_model::cycle::TrajectoryRow;
use finstack_model::fin_model::sample_time_s;
use finstack_model::reference::Reference;
use finstack_rt::alloc::SystemCalls;
use finstack_rt::latency::{LatencyFigures, LatencyHistogram, Outlier, OutlierLog};
use finstack_rt::{now_ns, termination_requested, PeriodicClock, Release, RtReport};
use finstack_wire::ipc::{Ipc, IpcError, PublisherId, TopicPublisher, TopicSubscriber};
use finstack_wire::samples::{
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
    /// Valve samples from a publisher that is not the fin's valve driver (never taken as an
    /// acknowledgement).
    #[serde(default)]
    pub foreign_valve_samples: u64,
    /// Swap requests refused (unknown or stale source, unknown command).
    pub refused_controls: u64,
    /// Cycles this controller instance skipped at its start because it resumed a run that
    /// an earlier instance began (`run-clock.json`), i.e. the cycle it resumed at.
    pub resumed_at_k: Option<u64>,
}

/// Runs one publish and adds the system-allocator calls it made on this thread to `count`
/// (two relaxed atomic loads; see [`ControllerCounters::allocations_in_sends`]).
fn counting_allocations<R>(count: &mut u64, publish: impl FnOnce() -> R) -> R {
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

impl LoopSettings {
    /// The highest state index a source may send: the one after the last cycle.
    fn max_state_k(&self) -> u64 {
        self.last_k.saturating_add(1)
    }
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
    /// Who may send this fin states (its plant emulators, hardware driver, registered nodes).
    state_sources: Origins,
    /// Who may acknowledge its commands (its valve driver).
    valve_drivers: Origins,
    followed: Option<u32>,
    /// Where the followed source is shared with the controller's recorder thread.
    followed_share: Option<Arc<FollowedShare>>,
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
    /// A resumed run: what each fin followed at the start.
    resumed: Vec<FinResume>,
}

impl FinLoop {
    fn new(cfg: &Config, settings: LoopSettings, id: u32, ports: ControllerPorts) -> Self {
        Self {
            id,
            settings,
            ctl: Adrc::new(&cfg.controller.gains(), cfg.loop_.period_s),
            reference: Reference::from(&cfg.fin_reference(id)),
            ports,
            hist: ControllerHistograms::default(),
            miss_events: OutlierLog::with_capacity(OUTLIER_CAPACITY),
            counters: ControllerCounters::default(),
            newest: None,
            sources: [None; MAX_SOURCES],
            state_sources: Origins::new(id, Sender::StateSource { registered: cfg.controller.state_nodes.clone() }),
            valve_drivers: Origins::new(id, Sender::ValveDriver),
            followed: None,
            followed_share: None,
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
        let (settings, sources, rejected, origins, port) = (
            &self.settings,
            &mut self.sources,
            &mut self.counters.rejected_states,
            &mut self.state_sources,
            &self.ports.state,
        );
        let n = port.drain_with_origin(|publisher, s| {
            if origins.admits(publisher, port) {
                accept_state(sources, rejected, settings, now, publisher, s);
            } else {
                rejected.foreign_publisher += 1;
            }
        })?;
        self.counters.states_received += n as u64;
        if self.followed.is_none() {
            // Follow the initial source once it delivers, else the first that delivered.
            let initial = self.initial_source;
            if let Some(id) = self
                .sources
                .iter()
                .flatten()
                .find(|slot| initial.is_none_or(|id| slot.source_id == id))
                .map(|slot| slot.source_id)
            {
                self.follow(id);
            }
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
            latest.k.saturating_add(self.settings.stale_after_periods) >= k
        } else {
            age_ns <= self.settings.stale_after_ns
        };
        if !fresh {
            return (control_status::STALE_SOURCE, age_ns);
        }
        self.follow(c.source_id);
        self.newest = Some(latest);
        self.counters.source_switches += 1;
        self.mode = Mode::Reseed;
        self.switch_unannounced = true;
        (control_status::SWITCHED, age_ns)
    }

    /// Follows source `id` from now on, and shares it with the recorder thread (one atomic
    /// store).
    fn follow(&mut self, id: u32) {
        self.followed = Some(id);
        if let Some(share) = &self.followed_share {
            share.set(self.id, id);
        }
    }

    /// Whether the valve driver acknowledged a command within `stale_after_periods`. A
    /// receive error is counted and the loop goes on; another publisher's valve samples are
    /// counted and never taken as an acknowledgement.
    fn actuation_missing(&mut self, release_ns: u64) -> bool {
        let mut ack = self.last_ack_ns;
        let (port, origins, foreign) =
            (&self.ports.valve, &mut self.valve_drivers, &mut self.counters.foreign_valve_samples);
        let drained = port.drain_with_origin(|publisher, v| {
            if !origins.admits(publisher, port) {
                *foreign += 1;
            } else if v.flags & valve_flags::FROM_COMMAND != 0 {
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
            resumed: Vec::new(),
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

    /// Shares every fin's followed source (from now on, and the choices made so far) with a
    /// [`FollowedShare`], for the controller's recorder thread to persist.
    pub fn share_followed(&mut self) -> Arc<FollowedShare> {
        let share = FollowedShare::new(&self.fin_ids());
        for f in &mut self.fins {
            if let Some(id) = f.followed {
                share.set(f.id, id);
            }
            f.followed_share = Some(Arc::clone(&share));
        }
        share
    }

    /// A restarted controller: every fin in `persisted` follows what its predecessor
    /// followed, whatever `--follow` said. Call before
    /// [`ControllerLoop::wait_for_first_states`]; [`ControllerLoop::resumed_following`] then
    /// tells whether each source delivered. A fin whose source is gone holds: nothing else is
    /// followed unless a swap asks for it.
    pub fn resume_following(&mut self, persisted: &FollowedSources) {
        for f in &mut self.fins {
            if let Some(&id) = persisted.fins.get(&f.id) {
                f.initial_source = Some(id);
                f.follow(id);
            }
        }
        self.resumed =
            self.fins.iter().map(|f| FinResume { fin: f.id, following: f.followed, delivering: false }).collect();
    }

    /// After [`ControllerLoop::resume_following`] and the wait for the first states: what each
    /// fin follows and whether that source has delivered (kept for the report).
    pub fn resumed_following(&mut self) -> &[FinResume] {
        for (r, f) in self.resumed.iter_mut().zip(&self.fins) {
            r.following = f.followed;
            r.delivering = f.newest.is_some();
        }
        &self.resumed
    }

    /// Looks up the publishers of every fin's valve topic that are there now, before the
    /// first release, so that the loop finds its valve driver known (the state topics' were
    /// looked up as their first states arrived).
    pub fn identify_peers(&mut self) {
        for f in &mut self.fins {
            f.valve_drivers.prime(&f.ports.valve);
            f.state_sources.prime(&f.ports.state);
        }
    }

    /// What identifying publishers has cost the loop so far (iceoryx2's registry reads,
    /// counted on a real-time thread only).
    pub fn peer_lookups(&self) -> SystemCalls {
        let mut c = SystemCalls::default();
        for f in &self.fins {
            c.add(f.state_sources.lookup_cost());
            c.add(f.valve_drivers.lookup_cost());
        }
        c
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
            c.foreign_valve_samples += x.foreign_valve_samples;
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
        let stall_ns = finstack_rt::take_stall_request_ns();
        if stall_ns > 0 {
            finstack_rt::burn_until_ns(now_ns() + stall_ns);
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
    pub fn report(&self, rt: RtReport, loop_allocations: Option<finstack_rt::alloc::RtAllocStats>) -> ControllerReport {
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
            peer_lookups: self.peer_lookups(),
            resumed_following: self.resumed.clone(),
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
    settings: &LoopSettings,
    now_ns: u64,
    publisher: PublisherId,
    s: StateSample,
) {
    if !s.y_mm.is_finite() {
        rejected.non_finite += 1;
        return;
    }
    if settings.lockstep && s.k > settings.max_state_k() {
        // Lockstep: k is the cycle the state is for, and a k past the run (near u64::MAX,
        // say) would end a resumed loop at once. In freerun it is the source's own read
        // count (a hardware driver's runs ahead of the releases) and nothing uses it.
        rejected.invalid_index += 1;
        return;
    }
    if s.y_mm.abs() > settings.max_abs_y_mm {
        rejected.out_of_range += 1;
        return;
    }
    if s.sample_time_ns > now_ns.saturating_add(FUTURE_TOLERANCE_NS) {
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
