//! What the logger reports: `logger.json`, per topic and source, what was recorded and lost,
//! and why recording failed.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use finstack_wire::ipc::IpcError;

/// Why recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// Opening a port or receiving failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// Writing a file failed.
    #[error("writing {path}: {detail}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
}

/// What the logger saw of one producer instance (one publisher port: a restarted process is a
/// new instance) on one topic.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceCounts {
    /// The sample's `source_id`.
    pub source_id: u32,
    /// iceoryx2's unique id of the publisher, hex.
    pub publisher: String,
    /// Samples recorded.
    pub recorded: u64,
    /// Samples missing between recorded ones (sequence gaps).
    pub lost: u64,
    /// Samples whose sequence number did not increase.
    pub out_of_order: u64,
    /// First sequence number recorded.
    pub first_seq: u64,
    /// Last sequence number recorded.
    pub last_seq: u64,
    /// Timestamp of the first sample recorded, CLOCK_MONOTONIC ns.
    pub first_stamp_ns: u64,
    /// Timestamp of the last sample recorded, ns.
    pub last_stamp_ns: u64,
    /// The publisher is not the topic's own sender (a stranger's samples, or a controller
    /// elsewhere that a tunnel relays): recorded, but counted apart from the fin's producers.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub foreign: bool,
}

/// What the logger's drains cost in allocator calls (the logger's own allocation proof): the
/// drains run as the controller's loop does, inside `finstack_rt::alloc::enter_rt`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DrainCost {
    /// Drains run.
    pub drains: u64,
    /// Messages they recorded.
    pub messages: u64,
    /// System-allocator calls they made.
    pub system_allocations: u64,
    /// Small allocations they took from the fixed pool.
    pub pool_allocations: u64,
    /// Of both, those made for a publisher seen for the first time (its look-up in
    /// iceoryx2's registry and its entry): a peer change, not a message. The rest is the
    /// start of each chunk (the mcap crate's per-chunk state): a few per checkpoint.
    pub new_publisher_allocations: u64,
}

/// What `fin-logger` writes to `logger.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LoggerReport {
    /// topic → one entry per producer instance.
    pub topics: BTreeMap<String, Vec<SourceCounts>>,
    /// Rows written to `trajectory.csv`.
    pub trajectory_rows: u64,
    /// Segment number: 0 for the first logger of a run, n for the n-th restart.
    pub segment: u32,
    /// The MCAP file.
    pub recording: String,
    /// The trajectory file.
    pub trajectory: String,
    /// Scheduling obtained (filled in by `fin-logger`).
    pub rt: Option<finstack_rt::RtReport>,
    /// topic → samples received but not in the recording because writing it failed (the
    /// first write error, e.g. a full disk, ends the recording; the logger keeps counting).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub unwritten: BTreeMap<String, u64>,
    /// Telemetry rows not in the trajectory file because writing it failed.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub unwritten_trajectory_rows: u64,
    /// Telemetry samples of a publisher other than the fin's own controller (a stranger, or a
    /// controller elsewhere whose samples a tunnel relays): recorded in the MCAP under that
    /// publisher's counts, never rows of the trajectory.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub foreign_telemetry: u64,
    /// The write errors, one line per file (empty when all went well).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub write_errors: Vec<String>,
    /// The logger stopped cleanly and drained every topic; `false` in the checkpoints, so a
    /// report left by a killed logger says that samples after its last checkpoint are missing.
    #[serde(default)]
    pub finished: bool,
    /// The segment was finished because it reached `[recording] segment_mb` or `segment_s`;
    /// the next segment goes on from its last sample.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub rotated: bool,
    /// The recording's message encoding (`cdr` or `json`; absent: `json`, as before it could
    /// be chosen).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoding: Option<String>,
    /// The drains' allocator calls, the whole logger's so far (absent without the counting
    /// allocator).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drain: Option<DrainCost>,
    /// Several fins: each fin's trajectory file of this segment (`fins/<id>/trajectory.csv`,
    /// `fins/<id>/trajectory.<n>.csv`) and its rows; `trajectory` and `trajectory_rows` above
    /// are then the first fin's file and the rows of all. Empty for one fin.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fins: Vec<FinTrajectoryFile>,
}

/// One fin's trajectory file of a logger segment (`logger.json`'s `fins`).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FinTrajectoryFile {
    /// Fin id.
    pub id: u32,
    /// The file, relative to the run directory.
    pub trajectory: String,
    /// Rows written.
    pub trajectory_rows: u64,
    /// Telemetry rows not in the file because writing it failed.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub unwritten_trajectory_rows: u64,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}
