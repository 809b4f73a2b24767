//! A segment: the MCAP it writes with every channel, its report, and each fin's trajectory
//! file (the first logger's, a restarted one's, or a rotation's).

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Instant;

use finstack_config::{RecordingConfig, RecordingEncoding};
use finstack_data::recording::segment_file;
use finstack_data::trajectory::TRAJECTORY_HEADER;
use finstack_wire::encoding;
use finstack_wire::ipc::TopicSample;
use finstack_wire::recording::{fin_channel, StealSample};
use finstack_wire::samples::{
    CommandSample, ControlReply, ControlSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};

use super::{mcap_end_without_summary, CommitFile, LoggerReport, RecorderError, SharedFile, SourceCounts};

pub(super) fn write_err(path: &Path, e: impl std::fmt::Display) -> RecorderError {
    RecorderError::Write { path: path.to_path_buf(), detail: e.to_string() }
}

/// One fin's trajectory file of the current segment.
pub(super) struct TrajectoryFile {
    pub(super) file: CommitFile,
    pub(super) path: PathBuf,
    /// The file relative to the run directory.
    pub(super) name: String,
    pub(super) rows: u64,
    /// `rows` as of the last commit.
    pub(super) committed_rows: u64,
    pub(super) unwritten_rows: u64,
}

/// What a segment writes to: the MCAP, its report, and when it began.
pub(super) struct Segment {
    pub(super) mcap: mcap::Writer<SharedFile>,
    pub(super) file: SharedFile,
    pub(super) path: PathBuf,
    pub(super) report_path: PathBuf,
    pub(super) report: LoggerReport,
    /// `report.topics` as of the last MCAP commit: what the file holds.
    pub(super) committed_topics: BTreeMap<String, Vec<SourceCounts>>,
    pub(super) started: Instant,
}

/// The MCAP channel ids of one segment, in the order the recorder opens them.
pub(super) struct ChannelIds {
    /// Per fin: state, command, valve, telemetry, params, control, control_reply.
    pub(super) fins: Vec<[u16; 7]>,
    /// Per core: stall, steal.
    pub(super) cores: Vec<[u16; 2]>,
}

/// Creates segment `n`'s MCAP in `dir` with every channel, and its report.
pub(super) fn open_segment(
    dir: &Path,
    n: u32,
    settings: &RecordingConfig,
    rt: Option<finstack_rt::RtReport>,
    fins: &[u32],
    cores: &[usize],
) -> Result<(Segment, ChannelIds), RecorderError> {
    let path = dir.join(segment_file("recording", "mcap", n));
    let file = SharedFile(Rc::new(RefCell::new(
        CommitFile::create(&path, mcap_end_without_summary()).map_err(|e| write_err(&path, e))?,
    )));
    let compression = (settings.zstd_level > 0).then_some(mcap::Compression::Zstd);
    // One chunk per checkpoint (chunk_size None), held in memory until then
    // (disable_seeking): the file on disk changes only at a commit.
    let mut mcap = mcap::WriteOptions::new()
        .chunk_size(None)
        .disable_seeking(true)
        .compression(compression)
        .compression_level(settings.zstd_level.max(0) as u32)
        .compression_threads(0)
        // Message indexes would add 16 uncompressed bytes per message (a third of the file);
        // readers find every message through the chunk indexes of the summary.
        .emit_message_indexes(false)
        .profile(if settings.encoding == RecordingEncoding::Cdr { "ros2" } else { "" })
        .library("finstack")
        .create(file.clone())
        .map_err(|e| write_err(&path, e))?;
    let encoding = settings.encoding;
    let mut schemas: BTreeMap<&str, u16> = BTreeMap::new();
    let mut open = |channel: String, (name, schema_encoding, data): (&'static str, &'static str, Vec<u8>)| {
        let schema_id = match schemas.get(name) {
            Some(&id) => id,
            None => {
                let id = mcap.add_schema(name, schema_encoding, &data).map_err(|e| write_err(&path, e))?;
                schemas.insert(name, id);
                id
            }
        };
        mcap.add_channel(schema_id, &channel, encoding::message_encoding(encoding), &BTreeMap::new())
            .map_err(|e| write_err(&path, e))
    };
    let mut ids = ChannelIds { fins: Vec::new(), cores: Vec::new() };
    for &fin in fins {
        let ch = |topic: &str| fin_channel(fin, topic);
        ids.fins.push([
            open(ch(StateSample::TOPIC), encoding::schema::<StateSample>(encoding))?,
            open(ch(CommandSample::TOPIC), encoding::schema::<CommandSample>(encoding))?,
            open(ch(ValveSample::TOPIC), encoding::schema::<ValveSample>(encoding))?,
            open(ch(TelemetrySample::TOPIC), encoding::schema::<TelemetrySample>(encoding))?,
            open(ch(ParamSample::TOPIC), encoding::schema::<ParamSample>(encoding))?,
            open(ch(ControlSample::TOPIC), encoding::schema::<ControlSample>(encoding))?,
            open(ch(ControlReply::TOPIC), encoding::schema::<ControlReply>(encoding))?,
        ]);
    }
    for &core in cores {
        ids.cores.push([
            open(format!("/host/{core}/stall"), encoding::schema::<StallSample>(encoding))?,
            open(format!("/host/{core}/steal"), encoding::schema::<StealSample>(encoding))?,
        ]);
    }
    let several = fins.len() > 1;
    let trajectory = segment_file("trajectory", "csv", n);
    let report = LoggerReport {
        rt,
        segment: n,
        recording: segment_file("recording", "mcap", n),
        trajectory: match fins.first() {
            Some(id) if several => format!("fins/{id}/{trajectory}"),
            _ => trajectory,
        },
        encoding: Some(encoding::message_encoding(encoding).to_string()),
        ..LoggerReport::default()
    };
    let report_path = dir.join(segment_file("logger", "json", n));
    let seg =
        Segment { mcap, file, path, report_path, report, committed_topics: BTreeMap::new(), started: Instant::now() };
    Ok((seg, ids))
}

/// Creates fin `fin`'s trajectory file of segment `n` with its header.
pub(super) fn open_trajectory(dir: &Path, fin: u32, n: u32, several: bool) -> Result<TrajectoryFile, RecorderError> {
    let file = segment_file("trajectory", "csv", n);
    let name = if several { format!("fins/{fin}/{file}") } else { file };
    let path = dir.join(&name);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| write_err(parent, e))?;
    }
    let mut file = CommitFile::create(&path, Vec::new()).map_err(|e| write_err(&path, e))?;
    writeln!(file, "{TRAJECTORY_HEADER}").map_err(|e| write_err(&path, e))?;
    Ok(TrajectoryFile { file, path, name, rows: 0, committed_rows: 0, unwritten_rows: 0 })
}
