//! `fin-plant`: the fin model driven by the applied valve voltages, u_eff = lower − upper
//! (DESIGN.md §2, §4). A hardware driver is any process that speaks the same two topics.
//!
//! - `lockstep`: on valve sample k (one produced for command k) advance one period and publish
//!   the state for t_{k+1}. The model's time is k·period, never the wall clock, and the state
//!   of k = 0 is published before the controller's first release: bit-identical to
//!   `finstack sim`.
//! - `freerun`: its own absolute-time clock at `rate_hz`; each tick applies the newest valve
//!   output (0 V when the valve driver has gone silent) and publishes the newest state.
//!
//! Only the fin's valve driver moves the model ([`crate::origin`]): another
//! publisher's valve samples are counted (`foreign_publisher`) and dropped, and so is a
//! sample of the valve driver's whose fields are out of range (`invalid`).

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::origin::{Origins, Sender};
use finstack_config::{Config, PlantMode};
use finstack_model::fin_model::{FinPlant, PlantOutput};
use finstack_rt::alloc::{RtAllocStats, SystemCalls};
use finstack_rt::{now_ns, termination_requested, PeriodicClock, RtReport};
use finstack_wire::ipc::{Ipc, IpcError, TopicPublisher, TopicSubscriber};
use finstack_wire::samples::{state_flags, valve_flags, StateSample, ValveSample};

/// Lockstep: how often an idle emulator re-offers its current state to late subscribers.
pub const LOCKSTEP_IDLE_POLL: Duration = Duration::from_millis(10);

/// Valve samples the emulator's subscriber holds unread.
pub const VALVE_BUFFER: usize = 64;

/// In freerun, a valve output older than this many periods is treated as vented.
pub const VALVE_SILENT_PERIODS: u64 = 3;

/// Counters of one emulator run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlantCounters {
    /// States published.
    pub states: u64,
    /// Valve samples received.
    pub valve_samples: u64,
    /// Lockstep: valve samples whose command index was not the plant's current k.
    pub out_of_step: u64,
    /// Freerun: ticks that applied 0 V because the valve driver was silent.
    pub silent_valve_ticks: u64,
    /// Failed publishes.
    pub publish_errors: u64,
    /// Valve samples from a publisher that is not the fin's valve driver: counted, never
    /// applied.
    #[serde(default)]
    pub foreign_publisher: u64,
    /// Valve samples of the valve driver with a field out of range (a non-finite or
    /// out-of-range voltage, a command index past the run's last cycle): counted, never
    /// applied.
    #[serde(default)]
    pub invalid: u64,
    /// System-allocator calls made inside publishes (included in the loop's total): iceoryx2
    /// connecting a newly joined subscriber.
    #[serde(default)]
    pub allocations_in_sends: SystemCalls,
}

/// What `fin-plant` writes to `plant.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantReport {
    /// Scheduling obtained.
    pub rt: RtReport,
    /// `lockstep` or `freerun`.
    pub mode: PlantMode,
    /// `source_id` stamped on the states.
    pub source_id: u32,
    /// Counters.
    pub counters: PlantCounters,
    /// Allocator activity inside the loop (`None` when `RtAllocator` is not installed).
    #[serde(default)]
    pub loop_allocations: Option<RtAllocStats>,
    /// The peer-connect part of `loop_allocations`: identifying publishers that joined while
    /// the loop ran ([`crate::origin`]) and connecting subscribers inside publishes.
    #[serde(default)]
    pub peer_connect: SystemCalls,
}

/// The plant emulator.
#[derive(Debug)]
pub struct PlantEmulator {
    plant: FinPlant,
    mode: PlantMode,
    source_id: u32,
    tick_ns: u64,
    valve: TopicSubscriber<ValveSample>,
    valve_drivers: Origins,
    max_v: f64,
    last_k: u64,
    state: TopicPublisher<StateSample>,
    seq: u64,
    counters: PlantCounters,
}

impl PlantEmulator {
    /// Opens the ports on `ipc`; the model advances by `period_s` (lockstep) or 1/`rate_hz`
    /// (freerun).
    pub fn new(cfg: &Config, ipc: &Ipc) -> Result<Self, IpcError> {
        let step_s = match cfg.plant.mode {
            PlantMode::Lockstep => cfg.loop_.period_s,
            PlantMode::Freerun => 1.0 / cfg.plant.rate_hz,
        };
        Ok(Self {
            plant: FinPlant::new(&cfg.fin_plant(cfg.fin.id).params(), step_s),
            mode: cfg.plant.mode,
            source_id: cfg.plant.source_id,
            tick_ns: (step_s * 1e9).round() as u64,
            valve: ipc.subscriber::<ValveSample>(VALVE_BUFFER)?,
            valve_drivers: Origins::new(cfg.fin.id, Sender::of::<ValveSample>(&cfg.controller)),
            max_v: cfg.valve.max_v,
            last_k: cfg.loop_.last_k(),
            state: ipc.publisher::<StateSample>()?,
            seq: 0,
            counters: PlantCounters::default(),
        })
    }

    fn publish(&mut self, out: PlantOutput) {
        publish_state(&self.state, &mut self.seq, &mut self.counters, self.source_id, self.mode, out);
    }

    /// Publishes the state of k = 0 (before anything else, so that the controller finds it).
    pub fn publish_initial(&mut self) {
        let out = self.plant.output();
        self.publish(out);
    }

    /// Runs until SIGINT/SIGTERM.
    pub fn run(&mut self) -> Result<(), IpcError> {
        match self.mode {
            PlantMode::Lockstep => self.run_lockstep(),
            PlantMode::Freerun => self.run_freerun(),
        }
    }

    fn run_lockstep(&mut self) -> Result<(), IpcError> {
        self.valve_drivers.prime(&self.valve);
        finstack_rt::alloc::enter_rt();
        let result = self.lockstep_loop();
        finstack_rt::alloc::leave_rt();
        result
    }

    fn lockstep_loop(&mut self) -> Result<(), IpcError> {
        while !termination_requested() {
            self.valve.wait(LOCKSTEP_IDLE_POLL)?;
            let mut published = false;
            let Self { plant, mode, source_id, valve, valve_drivers, max_v, last_k, state, seq, counters, .. } = self;
            valve.drain_with_origin(|origin, v| {
                counters.valve_samples += 1;
                if !valve_drivers.admits(origin, valve) {
                    counters.foreign_publisher += 1;
                    return;
                }
                if !valid(&v, *max_v, *last_k) {
                    counters.invalid += 1;
                    return;
                }
                if v.flags & valve_flags::FROM_COMMAND == 0 || v.flags & valve_flags::LOCKSTEP_STALL != 0 {
                    // A watchdog/shutdown vent, or the hold the controller sends while the
                    // state of its cycle is late: no new sample time in lockstep.
                    return;
                }
                if v.command_k != plant.k() {
                    // A (re)started plant, or one after an outage: join the controller's
                    // cycle, so that this sample yields the state for command_k + 1.
                    counters.out_of_step += 1;
                    plant.jump_to(v.command_k);
                }
                let out = plant.advance(v.lower_v - v.upper_v);
                publish_state(state, seq, counters, *source_id, *mode, out);
                published = true;
            })?;
            if !published {
                // Not stepping (no controller yet, or a restarted one): let late subscribers
                // receive the current state.
                self.state.update_connections()?;
            }
        }
        Ok(())
    }

    fn run_freerun(&mut self) -> Result<(), IpcError> {
        self.valve_drivers.prime(&self.valve);
        finstack_rt::alloc::enter_rt();
        let result = self.freerun_loop();
        finstack_rt::alloc::leave_rt();
        result
    }

    fn freerun_loop(&mut self) -> Result<(), IpcError> {
        let mut clock = PeriodicClock::new(now_ns() + self.tick_ns, self.tick_ns);
        let mut newest: Option<ValveSample> = None;
        while !termination_requested() {
            let tick = clock.wait();
            if termination_requested() {
                break;
            }
            let Self { valve, valve_drivers, max_v, last_k, counters, .. } = self;
            valve.drain_with_origin(|origin, v| {
                counters.valve_samples += 1;
                if !valve_drivers.admits(origin, valve) {
                    counters.foreign_publisher += 1;
                } else if !valid(&v, *max_v, *last_k) {
                    counters.invalid += 1;
                } else {
                    newest = Some(v);
                }
            })?;
            self.valve.clear_events()?;
            let silent =
                newest.is_none_or(|v| tick.wake_ns.saturating_sub(v.applied_ns) > VALVE_SILENT_PERIODS * self.tick_ns);
            let u = match newest {
                Some(v) if !silent => v.lower_v - v.upper_v,
                _ => 0.0,
            };
            self.counters.silent_valve_ticks += u64::from(silent && newest.is_some());
            let out = self.plant.advance(u);
            self.publish(out);
            clock.finish(now_ns());
        }
        Ok(())
    }

    /// The report of the run so far.
    pub fn report(&self, rt: RtReport) -> PlantReport {
        PlantReport {
            rt,
            mode: self.mode,
            source_id: self.source_id,
            counters: self.counters,
            loop_allocations: finstack_rt::alloc::stats(),
            peer_connect: {
                let mut c = self.valve_drivers.lookup_cost();
                c.add(self.counters.allocations_in_sends);
                c
            },
        }
    }
}

/// Publishes one state of the model, counting it (or the failed publish).
fn publish_state(
    state: &TopicPublisher<StateSample>,
    seq: &mut u64,
    counters: &mut PlantCounters,
    source_id: u32,
    mode: PlantMode,
    out: PlantOutput,
) {
    let flags = if mode == PlantMode::Lockstep { state_flags::LOCKSTEP } else { 0 };
    let sample = StateSample::measured(&out, *seq, source_id, flags);
    *seq += 1;
    counters.states += 1;
    // iceoryx2 0.10 connects a subscriber that joined since the last publish inside it (and
    // its notifier collects the new listener set): the peer-connect cost, counted apart.
    let (sent, cost) = finstack_rt::alloc::count_system_calls(|| state.publish(sample));
    counters.publish_errors += u64::from(sent.is_err());
    counters.allocations_in_sends.add(cost);
}

/// Whether a valve sample's fields are usable: finite voltages in the valve range, and a
/// command index within the run (a `command_k` near `u64::MAX` would wrap the model's clock).
fn valid(v: &ValveSample, max_v: f64, last_k: u64) -> bool {
    let volts = |x: f64| x.is_finite() && (0.0..=max_v).contains(&x);
    volts(v.lower_v) && volts(v.upper_v) && v.command_k <= last_k
}
