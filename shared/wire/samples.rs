//! The wire types: fixed-size `#[repr(C)]` samples exchanged over iceoryx2 (DESIGN.md §2).
//!
//! Every sample carries a sequence number, CLOCK_MONOTONIC timestamps in nanoseconds
//! (comparable across processes on one host) and the `source_id` of its producer, so that a
//! hot swap is visible in the record. Type names are explicit and versioned: a process built
//! from an incompatible layout fails to open the service instead of misreading it.

use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;

/// Flag bits of [`StateSample::flags`].
pub mod state_flags {
    /// The plant emulator runs in lockstep with the controller.
    pub const LOCKSTEP: u32 = 1 << 0;
}

/// Flag bits of [`CommandSample::flags`] and [`TelemetrySample::flags`].
pub mod command_flags {
    /// The controller is holding (u = 0, observer frozen): no fresh valid state.
    pub const HOLD: u32 = 1 << 0;
    /// The state used in this cycle was stale (older than `stale_after_periods`).
    pub const STALE_STATE: u32 = 1 << 1;
    /// This cycle's `response` exceeded the deadline.
    pub const DEADLINE_MISS: u32 = 1 << 2;
    /// One or more releases before this cycle were skipped.
    pub const AFTER_SKIP: u32 = 1 << 3;
    /// The last cycle of the run.
    pub const LAST: u32 = 1 << 4;
    /// The controller switched to another state source at this cycle.
    pub const SOURCE_SWITCH: u32 = 1 << 5;
    /// No valve output acknowledged the recent commands (valve driver silent or dead).
    pub const NO_ACTUATION: u32 = 1 << 6;
    /// Lockstep: the state of cycle k was late (a host stall of the emulator). This hold
    /// command (u = 0, with [`HOLD`]) stands in until cycle k runs at the next release; a
    /// lockstep plant does not step on it.
    pub const LOCKSTEP_STALL: u32 = 1 << 7;
}

/// Commands of [`ControlSample::command`].
pub mod control_commands {
    /// Follow the state source `source_id` from the next cycle on.
    pub const FOLLOW_SOURCE: u32 = 1;
    /// Set the live parameters `params[..n_params]`, all at once at the next cycle
    /// (`finstack set`; `finstack_model::live`).
    pub const SET_PARAMS: u32 = 2;
}

/// Outcomes of [`ControlReply::status`].
pub mod control_status {
    /// Done: the controller follows the requested source from cycle `k` on.
    pub const SWITCHED: u32 = 1;
    /// Nothing to do: the controller already follows that source.
    pub const ALREADY_FOLLOWING: u32 = 2;
    /// Refused: no valid state sample of that source has reached the controller.
    pub const UNKNOWN_SOURCE: u32 = 3;
    /// Refused: the source's newest valid state is older than `stale_after_periods`
    /// (`age_ns` says how old).
    pub const STALE_SOURCE: u32 = 4;
    /// Refused: the command is not one of [`super::control_commands`].
    pub const UNKNOWN_COMMAND: u32 = 5;
    /// Done: every parameter of the request is applied from cycle `k` on.
    pub const APPLIED: u32 = 6;
    /// Refused: parameter `param` is not a live one, or its value breaks its rule; nothing
    /// of the request is applied.
    pub const INVALID_PARAM: u32 = 7;
    /// Refused: parameter `param` belongs to a sine reference and this fin's is not one;
    /// nothing of the request is applied.
    pub const NOT_A_SINE: u32 = 8;
    /// Refused: `n_params` is 0 or more than the request holds.
    pub const BAD_REQUEST: u32 = 9;
}

/// Values of [`ParamSample::origin`].
pub mod param_origin {
    /// The config's `[[schedule]]`.
    pub const SCHEDULE: u32 = 1;
    /// An operator (`finstack set`, here or through the bridge).
    pub const OPERATOR: u32 = 2;
    /// A restarted controller taking over its predecessor's values, at once.
    pub const RESUMED: u32 = 3;

    /// The code of `origin`.
    pub const fn of(origin: finstack_model::live::ChangeOrigin) -> u32 {
        use finstack_model::live::ChangeOrigin;
        match origin {
            ChangeOrigin::Schedule => SCHEDULE,
            ChangeOrigin::Operator => OPERATOR,
            ChangeOrigin::Resumed => RESUMED,
        }
    }
}

/// Most parameters one [`ControlSample`] sets.
pub const MAX_PARAMS_PER_REQUEST: usize = 8;

/// Flag bits of [`ValveSample::flags`].
pub mod valve_flags {
    /// Produced in response to a command (the lockstep plant advances only on these).
    pub const FROM_COMMAND: u32 = 1 << 0;
    /// The watchdog vented both channels: no fresh command for `watchdog_periods`.
    pub const WATCHDOG_VENTED: u32 = 1 << 1;
    /// Vented because the driver is shutting down.
    pub const SHUTDOWN_VENTED: u32 = 1 << 2;
    /// The command was clamped to the valve range.
    pub const CLAMPED: u32 = 1 << 3;
    /// The command was not finite and was replaced by venting.
    pub const REJECTED_COMMAND: u32 = 1 << 4;
    /// The command stood in for a lockstep stall ([`super::command_flags::LOCKSTEP_STALL`]):
    /// a lockstep plant does not advance on it.
    pub const LOCKSTEP_STALL: u32 = 1 << 5;
}

/// `fin/<id>/state`: one measurement of the fin, from the plant emulator or a hardware driver.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.StateSample.v1")]
#[repr(C)]
pub struct StateSample {
    /// Per-source sequence number, from 0.
    pub seq: u64,
    /// Model sample index k of this measurement (lockstep: the controller cycle it is for).
    pub k: u64,
    /// CLOCK_MONOTONIC time the measurement was taken, ns.
    pub sample_time_ns: u64,
    /// Model time t_k, s.
    #[serde(deserialize_with = "f64_or_null")]
    pub t_s: f64,
    /// Measured position y, mm.
    #[serde(deserialize_with = "f64_or_null")]
    pub y_mm: f64,
    /// True position z (emulator only; NaN from hardware), mm.
    #[serde(deserialize_with = "f64_or_null")]
    pub z_mm: f64,
    /// Effective input the fin saw, V.
    #[serde(deserialize_with = "f64_or_null")]
    pub u_eff_v: f64,
    /// Producer id.
    pub source_id: u32,
    /// [`state_flags`].
    pub flags: u32,
}

impl StateSample {
    /// The sample of plant output `out`, measured now: number `seq` of producer `source_id`.
    pub fn measured(out: &finstack_model::fin_model::PlantOutput, seq: u64, source_id: u32, flags: u32) -> Self {
        Self {
            seq,
            k: out.k,
            sample_time_ns: finstack_rt::now_ns(),
            t_s: out.t_s,
            y_mm: out.y_mm,
            z_mm: out.z_mm,
            u_eff_v: out.u_eff_v,
            source_id,
            flags,
        }
    }
}

/// `fin/<id>/command`: the controller's output for cycle k.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.CommandSample.v2")]
#[repr(C)]
pub struct CommandSample {
    /// Commands sent before this one by this controller, from 0 (contiguous: a gap is a lost
    /// sample).
    pub seq: u64,
    /// Cycle index k (lockstep: cycles run; freerun: the release index, so skips leave gaps).
    pub k: u64,
    /// Release time t_k, CLOCK_MONOTONIC ns.
    pub release_ns: u64,
    /// When the controller wrote this sample, just before loan → send, CLOCK_MONOTONIC ns.
    /// (The cycle's `response` ends after the send returned: telemetry's `publish_ns`.)
    pub written_ns: u64,
    /// `seq` of the state sample used.
    pub state_seq: u64,
    /// Command u_k, V.
    #[serde(deserialize_with = "f64_or_null")]
    pub u_v: f64,
    /// Controller id.
    pub source_id: u32,
    /// [`command_flags`].
    pub flags: u32,
}

/// `fin/<id>/valve`: what the valve driver applied.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.ValveSample.v1")]
#[repr(C)]
pub struct ValveSample {
    /// Per-driver sequence number, from 0.
    pub seq: u64,
    /// `k` of the command applied, or of the last one when vented.
    pub command_k: u64,
    /// Release time of that command, CLOCK_MONOTONIC ns.
    pub release_ns: u64,
    /// When the output was applied, CLOCK_MONOTONIC ns.
    pub applied_ns: u64,
    /// Lower-chamber channel, V.
    #[serde(deserialize_with = "f64_or_null")]
    pub lower_v: f64,
    /// Upper-chamber channel, V.
    #[serde(deserialize_with = "f64_or_null")]
    pub upper_v: f64,
    /// The command as received, V.
    #[serde(deserialize_with = "f64_or_null")]
    pub u_cmd_v: f64,
    /// Driver id.
    pub source_id: u32,
    /// [`valve_flags`].
    pub flags: u32,
}

/// `fin/<id>/telemetry`: everything about controller cycle k — the paper's figures (z_d, y,
/// ẑ1, ẑ2, u, r) and the cycle's timestamps.
///
/// The figures repeat [`finstack_model::cycle::TrajectoryRow`]'s fields instead of embedding one: a flat
/// `#[repr(C)]` layout is what the stock `iox2` CLI and the recording's JSON schema show
/// field by field, and it keeps the pure model free of wire derives;
/// [`TelemetrySample::trajectory_row`] is the one place that maps between them.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.TelemetrySample.v2")]
#[repr(C)]
pub struct TelemetrySample {
    /// Cycles run before this one, from 0 (contiguous: a gap is a lost sample).
    pub seq: u64,
    /// Cycle index k: the trajectory row.
    pub k: u64,
    /// Release index (k plus the releases skipped so far).
    pub release_index: u64,
    /// Release time t_k, CLOCK_MONOTONIC ns.
    pub release_ns: u64,
    /// Actual wake-up, CLOCK_MONOTONIC ns.
    pub wake_ns: u64,
    /// When sending the command returned, CLOCK_MONOTONIC ns: the end of `response`.
    pub publish_ns: u64,
    /// `seq` of the state used.
    pub state_seq: u64,
    /// `sample_time_ns` of the state used.
    pub state_sample_ns: u64,
    /// t_k = k·period, s.
    #[serde(deserialize_with = "f64_or_null")]
    pub t_s: f64,
    /// z_d(t_k), mm.
    #[serde(deserialize_with = "f64_or_null")]
    pub z_d_mm: f64,
    /// y_k, mm (recorded as `z_mm`, the trajectory.csv column).
    #[serde(rename = "z_mm")]
    #[serde(deserialize_with = "f64_or_null")]
    pub y_mm: f64,
    /// ẑ1_k, mm.
    #[serde(deserialize_with = "f64_or_null")]
    pub z1_hat_mm: f64,
    /// ẑ2_k, mm/s.
    #[serde(deserialize_with = "f64_or_null")]
    pub z2_hat: f64,
    /// u_k, V.
    #[serde(deserialize_with = "f64_or_null")]
    pub u_v: f64,
    /// r_k, mm.
    #[serde(deserialize_with = "f64_or_null")]
    pub r_mm: f64,
    /// Total releases skipped so far.
    pub skipped_periods: u64,
    /// Total deadline misses so far.
    pub misses: u64,
    /// Controller id.
    pub source_id: u32,
    /// `source_id` of the state used.
    pub state_source_id: u32,
    /// [`command_flags`].
    pub flags: u32,
    /// The controller thread's CPU time from wake to publish, ns (saturates; the evidence
    /// of `finstack_rt::evidence`, the same for every fin of a release).
    pub cpu_ns: u32,
    /// Time runnable but not running from wake to publish, ns.
    pub run_delay_ns: u32,
    /// Time runnable but not running between the timer's wake-up and the thread running, ns.
    pub wake_run_delay_ns: u32,
    /// Voluntary context switches from wake to publish (it slept).
    pub voluntary_switches: u16,
    /// Involuntary context switches from wake to publish (the CPU was taken).
    pub involuntary_switches: u16,
    /// Padding to a multiple of 8 bytes.
    pub reserved: u32,
}

impl TelemetrySample {
    /// The cycle's evidence as stored (the lockstep wait is not stored: 0); unmeasured when
    /// no CPU time was (a cycle always takes some).
    pub fn evidence(&self) -> finstack_rt::evidence::CycleEvidence {
        finstack_rt::evidence::CycleEvidence {
            measured: self.cpu_ns > 0,
            wake_late_ns: self.wake_ns.saturating_sub(self.release_ns),
            wake_run_delay_ns: u64::from(self.wake_run_delay_ns),
            cycle_ns: self.publish_ns.saturating_sub(self.wake_ns),
            cpu_ns: u64::from(self.cpu_ns),
            run_delay_ns: u64::from(self.run_delay_ns),
            voluntary_switches: u64::from(self.voluntary_switches),
            involuntary_switches: u64::from(self.involuntary_switches),
            lockstep_wait_ns: 0,
            ..Default::default()
        }
    }

    /// Stores the cycle's `evidence` (saturating each figure to its field).
    pub fn set_evidence(&mut self, e: &finstack_rt::evidence::CycleEvidence) {
        let ns = |v: u64| u32::try_from(v).unwrap_or(u32::MAX);
        let n = |v: u64| u16::try_from(v).unwrap_or(u16::MAX);
        self.cpu_ns = ns(e.cpu_ns);
        self.run_delay_ns = ns(e.run_delay_ns);
        self.wake_run_delay_ns = ns(e.wake_run_delay_ns);
        self.voluntary_switches = n(e.voluntary_switches);
        self.involuntary_switches = n(e.involuntary_switches);
    }

    /// The trajectory row this telemetry sample records.
    pub fn trajectory_row(&self) -> finstack_model::cycle::TrajectoryRow {
        finstack_model::cycle::TrajectoryRow {
            k: self.k,
            t_s: self.t_s,
            z_d_mm: self.z_d_mm,
            y_mm: self.y_mm,
            z1_hat_mm: self.z1_hat_mm,
            z2_hat: self.z2_hat,
            u_v: self.u_v,
            r_mm: self.r_mm,
        }
    }
}

/// One live parameter's new value in a [`ControlSample`]: `param` is
/// `finstack_model::live::LiveParam::code`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.ParamValue.v1")]
#[repr(C)]
pub struct ParamValue {
    /// The parameter's code.
    pub param: u32,
    /// Padding.
    pub reserved: u32,
    /// Its new value.
    pub value: f64,
}

/// `fin/<id>/control`: operator commands to the controller (`finstack swap`, `finstack
/// set`), applied at the next cycle boundary.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.ControlSample.v3")]
#[repr(C)]
pub struct ControlSample {
    /// Per-issuer sequence number.
    pub seq: u64,
    /// Chosen by the issuer, unique per request; the controller's [`ControlReply`] carries
    /// it back. A request sent again with the same id gets the same answer.
    pub request_id: u64,
    /// When it was issued, CLOCK_MONOTONIC ns.
    pub issued_ns: u64,
    /// One of [`control_commands`].
    pub command: u32,
    /// `FOLLOW_SOURCE`'s argument: the state source to follow.
    pub source_id: u32,
    /// `SET_PARAMS`: how many of `params` are set.
    #[serde(default)]
    pub n_params: u32,
    /// Padding.
    #[serde(default)]
    pub reserved: u32,
    /// `SET_PARAMS`' arguments.
    #[serde(default)]
    pub params: [ParamValue; MAX_PARAMS_PER_REQUEST],
}

/// `fin/<id>/control_reply`: the controller's answer to a [`ControlSample`] — what it did, at
/// which cycle, or why it refused.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.ControlReply.v3")]
#[repr(C)]
pub struct ControlReply {
    /// Per-controller sequence number.
    pub seq: u64,
    /// The request answered.
    pub request_id: u64,
    /// Cycle at which the answer took effect.
    pub k: u64,
    /// Age of the requested source's newest valid state at that cycle, ns (`u64::MAX`: none).
    pub age_ns: u64,
    /// When the controller answered, CLOCK_MONOTONIC ns.
    #[serde(default)]
    pub answered_ns: u64,
    /// The command answered.
    pub command: u32,
    /// The source requested.
    pub source_id: u32,
    /// One of [`control_status`].
    pub status: u32,
    /// The source followed after the answer.
    pub following: u32,
    /// `SET_PARAMS` refused: the code of the parameter refused (0: none).
    #[serde(default)]
    pub param: u32,
    /// Padding.
    #[serde(default)]
    pub reserved: u32,
}

impl ParamSample {
    /// Where the change came from ([`param_origin`]; an unknown code reads as an operator's).
    pub fn change_origin(&self) -> finstack_model::live::ChangeOrigin {
        use finstack_model::live::ChangeOrigin;
        match self.origin {
            param_origin::SCHEDULE => ChangeOrigin::Schedule,
            param_origin::RESUMED => ChangeOrigin::Resumed,
            _ => ChangeOrigin::Operator,
        }
    }
}

/// `fin/<id>/params`: one live-parameter change as the controller applied it — from a
/// `finstack set` or the config's `[[schedule]]` (`finstack_model::live`).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.ParamSample.v1")]
#[repr(C)]
pub struct ParamSample {
    /// Per-controller sequence number, from 0.
    pub seq: u64,
    /// The cycle it was applied at: its first cycle.
    pub k: u64,
    /// The operator's request id (0: the schedule).
    pub request_id: u64,
    /// When it was applied, CLOCK_MONOTONIC ns.
    pub applied_ns: u64,
    /// The value in use before it.
    #[serde(deserialize_with = "f64_or_null")]
    pub from: f64,
    /// The new value.
    #[serde(deserialize_with = "f64_or_null")]
    pub to: f64,
    /// Cycles from `from` to `to`, the first included (1: at once).
    pub ramp_cycles: u64,
    /// The parameter's code (`finstack_model::live::LiveParam::code`).
    pub param: u32,
    /// One of [`param_origin`].
    pub origin: u32,
    /// Controller id.
    pub source_id: u32,
    /// Padding.
    pub reserved: u32,
}

/// `host/<core>/stall`: one stall of a core, seen by its `fin-sentinel` — a wake-up of a
/// SCHED_FIFO timer loop above every stack process that came later than the threshold. The
/// core could run nothing of the stack's for at least `late_ns` from `release_ns` on, and the
/// stall began no earlier than `prev_wake_ns`, the sentinel's previous wake-up: the stall is
/// `[release_ns, release_ns + late_ns]` for certain, and at most
/// `[prev_wake_ns, release_ns + late_ns]`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, Serialize, serde::Deserialize)]
#[type_name("finstack.StallSample.v2")]
#[repr(C)]
pub struct StallSample {
    /// Per-sentinel sequence number, from 0 (contiguous: a gap is a lost sample).
    pub seq: u64,
    /// The release the sentinel was due to wake at, CLOCK_MONOTONIC ns: the stall began no
    /// later than this.
    pub release_ns: u64,
    /// How late it woke, ns: the stall lasted at least this long.
    pub late_ns: u64,
    /// The sentinel's wake-up before this one, CLOCK_MONOTONIC ns (0: none): the stall began
    /// after it.
    #[serde(default)]
    pub prev_wake_ns: u64,
    /// The core.
    pub core: u32,
    /// Producer id: the core again (every sample names its producer; a core has one
    /// sentinel).
    pub source_id: u32,
}

impl StallSample {
    /// When the sentinel woke, ending the stall, ns.
    pub fn end_ns(&self) -> u64 {
        self.release_ns + self.late_ns
    }

    /// The earliest the stall can have begun: the previous wake-up (the release when there
    /// was none).
    pub fn earliest_start_ns(&self) -> u64 {
        if self.prev_wake_ns == 0 {
            self.release_ns
        } else {
            self.prev_wake_ns.min(self.release_ns)
        }
    }

    /// How much of `[from_ns, to_ns]` the stall covered for certain, ns.
    pub fn overlap_ns(&self, from_ns: u64, to_ns: u64) -> u64 {
        self.end_ns().min(to_ns).saturating_sub(self.release_ns.max(from_ns))
    }

    /// How much of `[from_ns, to_ns]` the stall can have covered, ns: from the previous
    /// wake-up on.
    pub fn overlap_bound_ns(&self, from_ns: u64, to_ns: u64) -> u64 {
        self.end_ns().min(to_ns).saturating_sub(self.earliest_start_ns().max(from_ns))
    }
}

/// Reads an `f64` field of a sample's JSON: serde_json writes a non-finite float (a hardware
/// state's `z_mm`, a held cycle's `r_mm`) as `null`, which reads back as NaN. A binary
/// encoding (CDR) holds the float itself.
fn f64_or_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    if d.is_human_readable() {
        Ok(<Option<f64> as serde::Deserialize>::deserialize(d)?.unwrap_or(f64::NAN))
    } else {
        <f64 as serde::Deserialize>::deserialize(d)
    }
}
