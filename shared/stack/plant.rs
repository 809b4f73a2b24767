//! `fin-plant`: the fin model driven by the applied valve voltages, u_eff = lower − upper
//! (DESIGN.md §2, §4). A hardware driver is any process that speaks the same two topics.
//!
//! - `lockstep`: on valve sample k (one produced for command k) advance one period and publish
//!   the state for t_{k+1}. The model's time is k·period, never the wall clock, and the state
//!   of k = 0 is published before the controller's first release: bit-identical to
//!   `finstack sim`.
//! - `freerun`: its own absolute-time clock at `rate_hz`; each tick applies the newest valve
//!   output (0 V when the valve driver has gone silent) and publishes the newest state.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::config::{Config, PlantMode};
use crate::model::fin_model::{FinPlant, PlantOutput};
use crate::rt::{now_ns, termination_requested, PeriodicClock, RtReport};
use crate::wire::ipc::{Ipc, IpcError, TopicPublisher, TopicSubscriber};
use crate::wire::samples::{state_flags, valve_flags, StateSample, ValveSample};

/// Lockstep: how often an idle emulator re-offers its current state to late subscribers.
pub const LOCKSTEP_IDLE_POLL: Duration = Duration::from_millis(10);

/// Valve samples the emulator's subscriber holds unread; the lockstep loop's reused buffer
/// has the same capacity, so a wake never grows it.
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
}

/// The plant emulator.
#[derive(Debug)]
pub struct PlantEmulator {
    plant: FinPlant,
    mode: PlantMode,
    source_id: u32,
    tick_ns: u64,
    valve: TopicSubscriber<ValveSample>,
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
            plant: FinPlant::new(&cfg.fin_plant(cfg.fin.id), step_s),
            mode: cfg.plant.mode,
            source_id: cfg.plant.source_id,
            tick_ns: (step_s * 1e9).round() as u64,
            valve: ipc.subscriber::<ValveSample>(VALVE_BUFFER)?,
            state: ipc.publisher::<StateSample>()?,
            seq: 0,
            counters: PlantCounters::default(),
        })
    }

    fn publish(&mut self, out: PlantOutput) {
        let flags = if self.mode == PlantMode::Lockstep { state_flags::LOCKSTEP } else { 0 };
        let sample = StateSample::measured(&out, self.seq, self.source_id, flags);
        self.seq += 1;
        self.counters.states += 1;
        self.counters.publish_errors += u64::from(self.state.publish(sample).is_err());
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
        // Allocated once, reused by every wake: a drain brings at most the subscriber's
        // VALVE_BUFFER samples (plus any that land while it drains, after which the grown
        // buffer is kept too).
        let mut received: Vec<ValveSample> = Vec::with_capacity(VALVE_BUFFER);
        while !termination_requested() {
            self.valve.wait(LOCKSTEP_IDLE_POLL)?;
            received.clear();
            self.valve.drain(|v| received.push(v))?;
            let mut published = false;
            for &v in &received {
                self.counters.valve_samples += 1;
                if v.flags & valve_flags::FROM_COMMAND == 0 || v.flags & valve_flags::LOCKSTEP_STALL != 0 {
                    // A watchdog/shutdown vent, or the hold the controller sends while the
                    // state of its cycle is late: no new sample time in lockstep.
                    continue;
                }
                if v.command_k != self.plant.k() {
                    // A (re)started plant, or one after an outage: join the controller's
                    // cycle, so that this sample yields the state for command_k + 1.
                    self.counters.out_of_step += 1;
                    self.plant.jump_to(v.command_k);
                }
                let out = self.plant.advance(v.lower_v - v.upper_v);
                self.publish(out);
                published = true;
            }
            if !published {
                // Not stepping (no controller yet, or a restarted one): let late subscribers
                // receive the current state.
                self.state.update_connections()?;
            }
        }
        Ok(())
    }

    fn run_freerun(&mut self) -> Result<(), IpcError> {
        let mut clock = PeriodicClock::new(now_ns() + self.tick_ns, self.tick_ns);
        let mut newest: Option<ValveSample> = None;
        while !termination_requested() {
            let tick = clock.wait();
            if termination_requested() {
                break;
            }
            let n = self.valve.drain(|v| newest = Some(v))?;
            self.valve.clear_events()?;
            self.counters.valve_samples += n as u64;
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
        PlantReport { rt, mode: self.mode, source_id: self.source_id, counters: self.counters }
    }
}
