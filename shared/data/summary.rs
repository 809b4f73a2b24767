// Long file: one concept, the schema of summary.json, one struct per section.
//! `summary.json` (DESIGN.md §6): what a run directory says about its run.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::attribution::{ByCause, MissEvent};
pub use finstack_model::live::ChangeOrigin;
use finstack_model::metrics::TrackingFigures;
use finstack_rt::latency::LatencyFigures;
use finstack_rt::platform::HostInfo;
use finstack_rt::RtReport;

/// The top level of `summary.json`: one definition that the launcher writes and the bench,
/// the report and the tests read. `sim` fills `tracking`; `run` adds the latency, deadline,
/// fault and platform sections, so a reader gets a parse error — not a silent `None` — when
/// one of them lacks a field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// The config's `name`.
    pub name: String,
    /// `sim` or `run`.
    pub kind: String,
    /// Number of cycles (trajectory rows).
    pub cycles: u64,
    /// Tracking figures.
    pub tracking: TrackingFigures,
    /// Latency figures per measure (`wake`, `compute`, `response`, `actuation`, `state_age`),
    /// ns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_ns: Option<BTreeMap<String, LatencyFigures>>,
    /// Deadline misses and skipped periods.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deadline: Option<DeadlineSection>,
    /// What went wrong and what the stack did about it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<FaultSection>,
    /// The machine and what each process obtained of it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub platform: Option<PlatformSection>,
    /// The hardware driver and its device (`finstack run --plant hardware|both`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hardware: Option<HardwareSection>,
    /// A stack of several fins (`[fins] count > 1`): each fin's tracking, in fin order; its
    /// trajectory is `fins/<id>/trajectory.csv`. `tracking` above is then the worst fin's
    /// (the largest max |r| after 1 s). Absent for one fin.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fins: Vec<FinSummary>,
    /// Every live-parameter change applied (`[[schedule]]`, `finstack set`), in the order
    /// applied; the recording has each on `/fin/<id>/params`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub live_changes: Vec<LiveChange>,
}

/// One live-parameter change in `summary.json` and `controller.json`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LiveChange {
    /// Fin id.
    pub fin: u32,
    /// The cycle it was applied at (its first cycle).
    pub k: u64,
    /// The parameter, by its config key (`controller.k`).
    pub param: finstack_model::live::LiveParam,
    /// The value in use before.
    pub from: f64,
    /// The new value.
    pub to: f64,
    /// Cycles from `from` to `to`, the first included (1: at once).
    pub ramp_cycles: u64,
    /// `schedule`, `operator` or `resumed`.
    pub origin: ChangeOrigin,
    /// The operator's request id (0 for the schedule).
    pub request_id: u64,
}

impl LiveChange {
    /// Fin `fin`'s change `c` as applied (`request_id` 0 for the schedule).
    pub fn applied(fin: u32, c: &finstack_model::live::AppliedChange, request_id: u64) -> Self {
        Self {
            fin,
            k: c.k,
            param: c.param,
            from: c.from,
            to: c.to,
            ramp_cycles: c.ramp_cycles,
            origin: c.origin,
            request_id,
        }
    }
}

/// One fin of a several-fin stack in `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinSummary {
    /// Fin id (`fin/<id>/…`).
    pub id: u32,
    /// The trajectory file, relative to the run directory.
    pub trajectory: String,
    /// Rows of the trajectory.
    pub cycles: u64,
    /// Tracking figures of the fin's measured cycles.
    pub tracking: TrackingFigures,
    /// Cycles the fin's controller held (no fresh state of its own); `None` for `sim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_cycles: Option<u64>,
    /// Cycles whose command for this fin left after the deadline; `None` for `sim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub misses: Option<u64>,
}

/// The trajectory file of fin `id` in a several-fin run directory.
pub fn fin_trajectory_path(id: u32) -> String {
    format!("fins/{id}/trajectory.csv")
}

/// The directory of fin `id`'s own files in the several-fin run directory `run_dir`:
/// `fins/<id>/` (its trajectory, its plant emulator's report; in the per-fin layout every
/// process's results).
pub fn fin_dir(run_dir: &std::path::Path, id: u32) -> std::path::PathBuf {
    run_dir.join("fins").join(id.to_string())
}

/// The worst fin's tracking (the largest max |r| after 1 s): the top-level `tracking` of a
/// several-fin run.
pub fn worst_tracking(fins: &[FinSummary]) -> Option<TrackingFigures> {
    fins.iter()
        .max_by(|a, b| a.tracking.max_abs_error_after_1s_mm.total_cmp(&b.tracking.max_abs_error_after_1s_mm))
        .map(|f| f.tracking.clone())
}

impl RunSummary {
    /// Writes pretty-printed JSON to `path`.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).expect("summary serialises");
        std::fs::write(path, text + "\n")
    }

    /// Reads a `summary.json`.
    pub fn read(path: &Path) -> std::io::Result<Self> {
        let text = std::fs::read_to_string(path)?;
        serde_json::from_str(&text).map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))
    }

    /// Why the run directory is incomplete (a full disk, say), one line per file.
    pub fn recording_errors(&self) -> &[String] {
        self.faults.as_ref().map_or(&[], |f| &f.recording_errors)
    }
}

/// The `deadline` section of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeadlineSection {
    /// The deadline, ns.
    pub deadline_ns: u64,
    /// Cycles whose `response` or `actuation` exceeded it.
    pub misses: u64,
    /// … of which by `response` (controller).
    pub response_misses: u64,
    /// … of which by `actuation` (valve driver).
    pub actuation_misses: u64,
    /// `misses` by cause ([`crate::attribution`]): platform, stack, unexplained (a miss
    /// beyond the events kept has no evidence: unexplained).
    #[serde(default)]
    pub by_cause: ByCause,
    /// The attributed misses (response and actuation) by `platform/<kind>`,
    /// `stack/<reason>` and `unexplained`.
    #[serde(default)]
    pub by_detail: BTreeMap<String, u64>,
    /// Releases never run.
    pub skipped_periods: u64,
    /// The skip events by cause.
    #[serde(default)]
    pub skips_by_cause: ByCause,
    /// Cycles whose `response` missed, by cycle number, each with its cause.
    pub miss_events: Vec<MissEvent>,
    /// Cycles whose `actuation` missed, by cycle number, each with its cause.
    pub actuation_miss_events: Vec<MissEvent>,
    /// Cycles after which releases were skipped (value: the cycle's length), with causes.
    pub skip_events: Vec<MissEvent>,
    /// What each core's sentinel saw: the evidence of the platform's misses.
    #[serde(default)]
    pub sentinels: Vec<SentinelWatch>,
    /// Steal time of each core over the run, ns (`/proc/stat`, one-tick resolution: the time
    /// the host ran something else on the vCPU): supporting evidence only.
    #[serde(default)]
    pub steal_ns_by_core: BTreeMap<String, u64>,
}

/// What one core's sentinel saw during a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SentinelWatch {
    /// The core.
    pub core: u32,
    /// A wake-up later than this was a stall, ns.
    pub threshold_ns: u64,
    /// Wake-ups (0 when only the recording was left).
    pub wakes: u64,
    /// Stalls seen.
    pub stalls: u64,
    /// The longest, ns.
    pub longest_stall_ns: u64,
    /// All of them together, ns.
    pub total_stall_ns: u64,
    /// Where the stalls were read: `report` (`sentinel-<core>.json`) or `recording` (the
    /// sentinel left no report: its `host/<core>/stall` messages).
    pub source: String,
}

/// The `faults` section of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSection {
    /// Cycles that reused the previous state (no new one had arrived).
    pub stale_states: u64,
    /// Cycles held (u = 0) for lack of a fresh state.
    pub held_cycles: u64,
    /// Commands the valve driver rejected (non-finite).
    pub rejected_commands: u64,
    /// Commands the valve driver dropped, by reason: `non_finite`, and `foreign_publisher`
    /// (published on the fin's command topic by anything but its controller).
    pub rejected_commands_by_reason: BTreeMap<String, u64>,
    /// `finstack swap` requests the controller refused (unknown or stale source).
    pub refused_swaps: u64,
    /// Receive errors the controller counted on `control` and `valve` (the loop went on).
    pub receive_errors: u64,
    /// State samples the controller rejected, by reason.
    pub rejected_states: RejectedStates,
    /// Samples every hop refused because their publisher was not the sender that hop takes
    /// them from (`finstack_stack::origin`), by `<topic>/<reader>`: `command/fin-valve`,
    /// `valve/fin-plant`, `valve/fin-hw`, `valve/fin-controller`, `state/fin-controller`,
    /// `control/fin-controller`.
    #[serde(default)]
    pub foreign_publisher: BTreeMap<String, u64>,
    /// Valve samples of the valve driver that the plant emulator or hardware driver refused
    /// for a field out of range.
    #[serde(default)]
    pub invalid_valve_samples: u64,
    /// Cycles without valve acknowledgement.
    pub missing_actuation_cycles: u64,
    /// Times the valve watchdog vented.
    pub watchdog_trips: u64,
    /// Switches of the followed state source.
    pub source_switches: u64,
    /// Logger segments (1 + logger restarts).
    pub logger_segments: u32,
    /// Where the recording has holes, and how many samples each lost.
    pub recording_gaps: Vec<RecordingGap>,
    /// Faults injected by `--fault`, with the reaction observed.
    pub injected: Vec<FaultReaction>,
    /// Samples missing from the recording, per topic.
    pub lost_samples: BTreeMap<String, u64>,
    /// Samples recorded, per topic: of the fin's own producers only.
    pub recorded_samples: BTreeMap<String, u64>,
    /// Samples recorded from foreign publishers (not the topic's own sender: a stranger, or
    /// a controller elsewhere relayed by a tunnel), per topic: in the recording, counted
    /// apart from `recorded_samples`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub foreign_samples: BTreeMap<String, u64>,
    /// Lockstep: valve samples that did not match the plant's step.
    pub out_of_step: u64,
    /// Samples the publishers sent that no segment recorded or counts in a gap, per topic:
    /// before a publisher's first recorded sample or after its last (a logger that was killed
    /// and not restarted, or stopped first); included in `lost_samples`. Without tallies, only
    /// the tail after a killed last logger, of producers that were not restarted.
    #[serde(default)]
    pub unrecorded_tail: BTreeMap<String, u64>,
    /// Samples the last logger received but could not write (e.g. a full disk), per topic;
    /// included in `lost_samples`.
    #[serde(default)]
    pub unwritten_samples: BTreeMap<String, u64>,
    /// Samples the stack's own publishers sent, per topic: each publisher's own count, a
    /// killed or restarted one's included (`tally.json`). For every topic, `recorded_samples`
    /// + `lost_samples` = `sent_samples`. Empty for a run without tallies.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub sent_samples: BTreeMap<String, u64>,
    /// Publishers that went uncounted because their process's tally page was full or could
    /// not be made, while the logger recorded them (their topics' `sent_samples` is short by
    /// what they sent).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub uncounted_publishers: u64,
    /// Why the recording or the run directory is incomplete (a full disk, say), one line per
    /// file; empty when everything was written.
    #[serde(default)]
    pub recording_errors: Vec<String>,
}

/// The `platform` section of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlatformSection {
    /// The host.
    pub host: HostInfo,
    /// What each process obtained (policy, priority, core, mlock).
    pub processes: BTreeMap<String, RtReport>,
    /// Allocator activity in the controller's loop.
    pub loop_allocations: Option<finstack_rt::alloc::RtAllocStats>,
    /// … of which made inside sends that connected a subscriber which joined the running
    /// stack (a monitor: `finstack top`, `iox2 service subscribe`); iceoryx2 0.10 makes
    /// them there.
    #[serde(default)]
    pub loop_allocations_in_sends: u64,
    /// Every real-time loop's allocator activity, by process (`fin-controller`, `fin-valve`,
    /// `fin-plant`, `fin-hw`, `fin-sentinel-<core>`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rt_loops: BTreeMap<String, LoopAllocations>,
    /// CPU time (user + system) of each process name per second of the run, ms/s, summed
    /// over its instances (each fin's plant emulator, say), read from `/proc/<pid>/stat` just
    /// before the stack stops.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub cpu_ms_per_s: BTreeMap<String, f64>,
    /// The platform's own settings for the controller's core (preemption model, interrupts,
    /// workqueues, `[rt] isolate`), read by the launcher as the run began.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settings: Option<finstack_rt::platform::PlatformSettings>,
}

/// What one real-time loop called of the system allocator (`platform.rt_loops`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoopAllocations {
    /// Everything the loop's thread called: its own calls and the peer-connect ones.
    pub total: finstack_rt::alloc::SystemCalls,
    /// The documented iceoryx2 peer-connect cost inside it: a send that connected a newly
    /// joined subscriber, the look-up of a newly joined publisher's node.
    pub peer_connect: finstack_rt::alloc::SystemCalls,
}

impl LoopAllocations {
    /// From a loop's allocator figures and the peer-connect part of them.
    pub fn new(stats: finstack_rt::alloc::RtAllocStats, peer_connect: finstack_rt::alloc::SystemCalls) -> Self {
        let total =
            finstack_rt::alloc::SystemCalls { allocations: stats.rt_system_allocations, frees: stats.rt_system_frees };
        Self { total, peer_connect }
    }

    /// The loop's own calls: the total less the peer-connect ones. The claim: 0.
    pub fn own(&self) -> finstack_rt::alloc::SystemCalls {
        finstack_rt::alloc::SystemCalls {
            allocations: self.total.allocations.saturating_sub(self.peer_connect.allocations),
            frees: self.total.frees.saturating_sub(self.peer_connect.frees),
        }
    }
}

/// A gap in the recording between two logger segments.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecordingGap {
    /// Topic.
    pub topic: String,
    /// Producer.
    pub source_id: u32,
    /// First missing sequence number.
    pub from_seq: u64,
    /// Samples missing.
    pub lost: u64,
    /// Last recorded sample before the gap, CLOCK_MONOTONIC ns.
    pub after_ns: u64,
    /// First recorded sample after the gap, ns.
    pub before_ns: u64,
}

/// Why a state sample was rejected.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RejectedStates {
    /// y was NaN or ±inf.
    pub non_finite: u64,
    /// |y| exceeded `max_abs_y_mm`.
    pub out_of_range: u64,
    /// The sequence number did not increase (same producer).
    pub sequence_backwards: u64,
    /// The sample time lay in the future.
    pub from_future: u64,
    /// More sources than [`finstack_stack::controller::MAX_SOURCES`] at once.
    pub too_many_sources: u64,
    /// From a publisher that is not one of the fin's state sources (its node is not the
    /// fin's plant emulator or hardware driver, nor a registered `controller.state_nodes`).
    #[serde(default)]
    pub foreign_publisher: u64,
    /// Lockstep: a cycle index `k` past the run's last cycle.
    #[serde(default)]
    pub invalid_index: u64,
}

impl RejectedStates {
    /// Adds `other`'s counts to these.
    pub fn add(&mut self, other: &RejectedStates) {
        self.non_finite += other.non_finite;
        self.out_of_range += other.out_of_range;
        self.sequence_backwards += other.sequence_backwards;
        self.from_future += other.from_future;
        self.too_many_sources += other.too_many_sources;
        self.foreign_publisher += other.foreign_publisher;
        self.invalid_index += other.invalid_index;
    }

    /// All rejections.
    pub fn total(&self) -> u64 {
        self.non_finite
            + self.out_of_range
            + self.sequence_backwards
            + self.from_future
            + self.too_many_sources
            + self.foreign_publisher
            + self.invalid_index
    }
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
    /// A hog or stall: the misses and skips in its window, by cause.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub causes: Option<ByCause>,
    /// … by `platform/<kind>`, `stack/<reason>` and `unexplained`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub details: BTreeMap<String, u64>,
    /// … and who held the core, as the kernel trace named them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub by: Vec<String>,
}

/// The `hardware` section of `summary.json`: the hardware drivers `fin-hw` and their devices,
/// added up (one device: its own figures), each device in `devices`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HardwareSection {
    /// The device: backend, address, unit (several: each, with its fins).
    pub device: String,
    /// `source_id` of the drivers' states.
    pub source_id: u32,
    /// How long before each release a read starts, ns.
    pub read_lead_ns: u64,
    /// The drivers' counters, added up.
    pub counters: HardwareCounters,
    /// Every loss of a link, in order of loss (each names its device and fins).
    pub outages: Vec<DeviceOutage>,
    /// Whether 0 V was written to every fin's channels when the drivers stopped.
    pub zeroed_on_exit: bool,
    /// Allocator activity in the drivers' loops, added up.
    pub loop_allocations: Option<finstack_rt::alloc::RtAllocStats>,
    /// Each device: one `fin-hw`.
    #[serde(default)]
    pub devices: Vec<HardwareDevice>,
}

/// One device and its `fin-hw` (`hardware.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HardwareDevice {
    /// Backend, address, unit.
    pub device: String,
    /// The fins it served.
    pub fins: Vec<u32>,
    /// `source_id` of its states.
    pub source_id: u32,
    /// How long before each release a read starts, ns.
    pub read_lead_ns: u64,
    /// Its driver's counters.
    pub counters: HardwareCounters,
    /// Every loss of its link, in order.
    pub outages: Vec<DeviceOutage>,
    /// Whether 0 V was written to its fins' channels when the driver stopped.
    pub zeroed_on_exit: bool,
    /// Allocator activity in its driver's loop.
    pub loop_allocations: Option<finstack_rt::alloc::RtAllocStats>,
}

impl HardwareSection {
    /// The section of `devices` (`None` without any).
    pub fn of_devices(devices: Vec<HardwareDevice>) -> Option<Self> {
        let first = devices.first()?;
        let mut s = HardwareSection {
            device: if devices.len() == 1 {
                first.device.clone()
            } else {
                let each: Vec<String> = devices.iter().map(|d| format!("{} (fins {:?})", d.device, d.fins)).collect();
                format!("{} devices: {}", devices.len(), each.join(", "))
            },
            source_id: first.source_id,
            read_lead_ns: first.read_lead_ns,
            counters: HardwareCounters::default(),
            outages: Vec::new(),
            zeroed_on_exit: devices.iter().all(|d| d.zeroed_on_exit),
            loop_allocations: None,
            devices: Vec::new(),
        };
        for d in &devices {
            s.counters.add(&d.counters);
            s.outages.extend(d.outages.iter().cloned());
            s.loop_allocations = match (s.loop_allocations, d.loop_allocations) {
                (None, a) => a,
                (Some(mut sum), Some(a)) => {
                    sum.rt_system_allocations += a.rt_system_allocations;
                    sum.rt_system_frees += a.rt_system_frees;
                    sum.pool_allocations += a.pool_allocations;
                    sum.pool_high_water = sum.pool_high_water.max(a.pool_high_water);
                    sum.pool_exhausted += a.pool_exhausted;
                    sum.pool_in_use += a.pool_in_use;
                    Some(sum)
                }
                (sum, None) => sum,
            };
        }
        s.outages.sort_by_key(|o| o.lost_ns);
        s.devices = devices;
        Some(s)
    }
}

/// Counters of one hardware-driver run (`hardware.json`, `summary.json`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct HardwareCounters {
    /// Reads sent to the device.
    pub reads: u64,
    /// States published (one per completed read).
    pub states: u64,
    /// Reads that timed out (nothing published).
    pub timed_out_reads: u64,
    /// Reads that failed otherwise (exception, malformed answer, closed link).
    pub failed_reads: u64,
    /// Read releases that found the link down (nothing sent, nothing published).
    pub reads_while_down: u64,
    /// Read releases missed because the loop was late (skipped, not replayed).
    pub skipped_reads: u64,
    /// Valve samples received.
    pub valve_samples: u64,
    /// Writes sent to the device (valve samples, silence vents, exit).
    pub writes: u64,
    /// Writes that timed out.
    pub timed_out_writes: u64,
    /// Writes that failed otherwise.
    pub failed_writes: u64,
    /// Valve samples not written because the link was down.
    pub writes_while_down: u64,
    /// Valve samples with a non-finite channel: 0 V written instead.
    pub rejected_non_finite: u64,
    /// Valve samples with a channel outside `[0, valve.max_v]`: 0 V written instead.
    pub rejected_out_of_range: u64,
    /// Times the valve driver fell silent and the driver wrote 0 V.
    pub silent_valve_vents: u64,
    /// Times the link was lost.
    pub outages: u64,
    /// Times a mended link came back (after 0 V was written to both channels).
    pub reconnects: u64,
    /// Connection attempts of the reconnect thread.
    pub reconnect_attempts: u64,
    /// Times the read clock was re-phased to the controller's releases.
    pub rephased: u64,
    /// Reads that started more than the wake-up margin after they were due because a write
    /// call was still going on (a write eats into the read lead).
    #[serde(default)]
    pub reads_delayed_by_write: u64,
    /// Completed reads answered after the release they were read for: that release found
    /// only the previous state (a stale state, or a hold).
    #[serde(default)]
    pub late_reads: u64,
    /// Failed state publishes.
    pub publish_errors: u64,
    /// System-allocator calls the loop made inside iceoryx2 sends and receives that connected a
    /// peer which joined after the driver started, and in looking up a valve-sample publisher
    /// that joined (is it the fin's valve driver?): the peer-connect cost, included in the
    /// loop's total.
    #[serde(default)]
    pub ipc_allocations: u64,
    /// … and frees made there.
    #[serde(default)]
    pub ipc_frees: u64,
    /// Valve samples from a publisher that is not the fin's valve driver: counted, never
    /// written to the device.
    #[serde(default)]
    pub foreign_publisher: u64,
    /// Valve samples of the valve driver with a release time more than a period ahead:
    /// written (their channels are checked apart), but not used to phase the reads.
    #[serde(default)]
    pub invalid_release: u64,
}

impl HardwareCounters {
    /// Adds `other`'s counts (several devices' drivers).
    pub fn add(&mut self, other: &HardwareCounters) {
        self.reads += other.reads;
        self.states += other.states;
        self.timed_out_reads += other.timed_out_reads;
        self.failed_reads += other.failed_reads;
        self.reads_while_down += other.reads_while_down;
        self.skipped_reads += other.skipped_reads;
        self.valve_samples += other.valve_samples;
        self.writes += other.writes;
        self.timed_out_writes += other.timed_out_writes;
        self.failed_writes += other.failed_writes;
        self.writes_while_down += other.writes_while_down;
        self.rejected_non_finite += other.rejected_non_finite;
        self.rejected_out_of_range += other.rejected_out_of_range;
        self.silent_valve_vents += other.silent_valve_vents;
        self.outages += other.outages;
        self.reconnects += other.reconnects;
        self.reconnect_attempts += other.reconnect_attempts;
        self.rephased += other.rephased;
        self.reads_delayed_by_write += other.reads_delayed_by_write;
        self.late_reads += other.late_reads;
        self.publish_errors += other.publish_errors;
        self.ipc_allocations += other.ipc_allocations;
        self.ipc_frees += other.ipc_frees;
        self.foreign_publisher += other.foreign_publisher;
        self.invalid_release += other.invalid_release;
    }
}

/// One loss of the hardware driver's link to its device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviceOutage {
    /// When the driver gave the link up, CLOCK_MONOTONIC ns.
    pub lost_ns: u64,
    /// The device (backend, address, unit) whose link it was.
    #[serde(default)]
    pub device: String,
    /// The fins that device serves (all of them lost their states).
    #[serde(default)]
    pub fins: Vec<u32>,
    /// When the mended link (0 V written first) was back in the loop; `None`: not before the
    /// driver stopped.
    pub restored_ns: Option<u64>,
    /// `restored_ns − lost_ns`, ms.
    pub outage_ms: Option<f64>,
    /// Why: `unplugged (fault plan)`, or the request error that broke the link.
    pub cause: String,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}
