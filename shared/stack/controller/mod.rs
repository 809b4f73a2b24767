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

use finstack_data::run_state::{FollowedSources, LiveValues, RunEpoch, RunStateShare};
use finstack_data::summary::RejectedStates;

use crate::origin::{Origins, Sender};
use finstack_config::{Config, PlantMode};
use finstack_data::summary::LiveChange;
use finstack_model::cycle::TrajectoryRow;
use finstack_model::live::{AppliedChange, LiveError, LiveParam, ParamChange};
use finstack_model::reference::Reference;
use finstack_rt::alloc::SystemCalls;
use finstack_rt::evidence::{CycleEvidence, ThreadClock, ThreadTimes};
use finstack_rt::latency::{LatencyFigures, LatencyHistogram, Outlier, OutlierLog};
use finstack_rt::{now_ns, termination_requested, PeriodicClock, Release, RtReport};
use finstack_wire::ipc::{Ipc, IpcError, PublisherId, TopicPublisher, TopicSubscriber};
use finstack_wire::samples::{
    command_flags, control_commands, control_status, param_origin, valve_flags, CommandSample, ControlReply,
    ControlSample, ParamSample, StateSample, TelemetrySample, ValveSample, MAX_PARAMS_PER_REQUEST,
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
    /// `fin/<id>/params`: every live-parameter change applied.
    pub params: TopicPublisher<ParamSample>,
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
            params: ipc.publisher_at::<ParamSample>(id)?,
        })
    }
}

/// The newest accepted state of one source.
mod fin;
mod params;
mod report;
mod run_loop;
mod sources;

use fin::{FinLoop, FinStep, LoopSettings};
use finstack_model::cycle::{FinControl, Mode};
pub use params::PARAM_LOG_CAPACITY;
use params::{LastSet, ParamLog};
use report::counting_allocations;
pub use report::{ControllerCounters, ControllerHistograms, ControllerReport, FinControllerReport, FinResume};
pub use run_loop::ControllerLoop;
use sources::SourceSlot;
