//! `fin-logger`: records every sample of every topic of one fin (DESIGN.md §2, §6).
//!
//! It is an ordinary subscriber with a deep buffer ([`finstack_wire::ipc::MAX_SUBSCRIBER_BUFFER`]
//! samples per topic) that wakes on its own timer every [`DRAIN_INTERVAL`] (nobody notifies
//! it: the controller's telemetry is sent without an event, which saves its cycle a
//! cross-core wake-up) and drains all four topics and the sentinels' `host/<core>/stall`, so
//! nothing is lost at 100 Hz or 1 kHz; safe overflow means a slow logger can never block a
//! publisher. Once a second it also records each stack core's steal time from `/proc/stat`
//! as `host/<core>/steal`. It writes
//!
//! - `trajectory.csv` from the telemetry (the same rows `finstack sim` writes);
//! - `recording.mcap`: one JSON-encoded channel per topic with a JSON schema, log time =
//!   receive time and publish time = the sample's own timestamp (both as UNIX-epoch ns), so
//!   Foxglove and PlotJuggler open it as is;
//! - `logger.json`: per topic and source, samples recorded and gaps in the sequence numbers.
//!
//! **A finished file at every checkpoint.** Both files are written through a [`CommitFile`]:
//! what the writers produce stays in memory until the checkpoint (every
//! [`CHECKPOINT_INTERVAL`]), which closes the MCAP chunk and puts the chunk plus a complete
//! MCAP end (DataEnd, a Footer without summary, the magic) on disk in one positioned write at
//! the end of the previous chunk, overwriting the previous end. So between two checkpoints
//! the file on disk is a finished MCAP that every standard reader opens (PyPI `mcap`'s
//! `make_reader(f).iter_messages()` reads it linearly: no summary, no index); a SIGKILLed
//! logger loses at most the samples since the last checkpoint, and its `logger.json` (written
//! right after the commit) counts exactly what the file holds. The last end written, by a
//! clean stop, is the crate's full summary with chunk indexes. A kill *during* the one write
//! can leave a partial chunk after the last complete one: the next logger repairs it
//! ([`repair_segment`]) before it starts its own segment.
//!
//! **Write errors never stop the logger.** The first failure (ENOSPC on a full disk, EIO…)
//! is reported once on stderr with the file and its filesystem; the file is cut back to its
//! last complete checkpoint (still a finished MCAP / whole CSV rows), writing that file
//! stops, and the logger keeps draining every topic and counting what it could not write
//! (`unwritten`, `unwritten_trajectory_rows`); on exit it still tries to write its report.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use finstack_data::trajectory::TRAJECTORY_HEADER;
use finstack_rt::{now_ns, termination_requested};
use finstack_wire::ipc::{Ipc, IpcError, PublisherId, TopicSample, TopicSubscriber, MAX_SUBSCRIBER_BUFFER};
use finstack_wire::samples::{CommandSample, StallSample, StateSample, TelemetrySample, ValveSample};

/// Longest time between two drains.
pub const DRAIN_INTERVAL: Duration = Duration::from_millis(10);
/// How often the files are flushed and `logger.json` rewritten: a SIGKILLed logger loses at
/// most this much, and its report still matches exactly what its files hold.
pub const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(250);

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

/// How a sample type is recorded.
pub trait Recordable: TopicSample + Serialize {
    /// Per-source sequence number.
    fn seq(&self) -> u64;
    /// Producer id.
    fn source_id(&self) -> u32;
    /// The sample's own CLOCK_MONOTONIC timestamp (publish or measurement time), ns.
    fn stamp_ns(&self) -> u64;
}

/// Implements [`Recordable`] from the name of a sample's timestamp field.
macro_rules! recordable {
    ($($ty:ty => $stamp:ident),* $(,)?) => {$(
        impl Recordable for $ty {
            fn seq(&self) -> u64 {
                self.seq
            }
            fn source_id(&self) -> u32 {
                self.source_id
            }
            fn stamp_ns(&self) -> u64 {
                self.$stamp
            }
        }
    )*};
}

recordable! {
    StateSample => sample_time_ns,
    CommandSample => written_ns,
    ValveSample => applied_ns,
    TelemetrySample => publish_ns,
}

impl Recordable for StallSample {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn source_id(&self) -> u32 {
        self.source_id
    }
    fn stamp_ns(&self) -> u64 {
        self.release_ns + self.late_ns
    }
}

/// `host/<core>/steal` in the recording: a core's steal time, sampled once a second from
/// `/proc/stat` by the logger (one-tick resolution; supporting evidence for the sentinels).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct StealSample {
    /// Per-core sequence number.
    pub seq: u64,
    /// When it was read, CLOCK_MONOTONIC ns.
    pub sample_ns: u64,
    /// Steal time since the logger started, ns.
    pub steal_ns: u64,
    /// Steal time since the previous sample, ns.
    pub interval_steal_ns: u64,
    /// The core.
    pub core: u32,
    /// Producer id: the core again.
    pub source_id: u32,
}

/// How often the steal time is sampled.
pub const STEAL_INTERVAL: Duration = Duration::from_secs(1);

/// The payload of `sample`'s MCAP message: its JSON (serde field names; a non-finite float
/// is `null`). The bridge publishes the same bytes on Zenoh.
pub fn encode_message<T: Serialize>(sample: &T) -> Vec<u8> {
    serde_json::to_vec(sample).expect("samples serialise")
}

/// The MCAP channel (topic) of a fin's topic: `/fin/<id>/<topic>`.
pub fn fin_channel(fin: u32, topic: &str) -> String {
    format!("/fin/{fin}/{topic}")
}

/// A JSON schema for `T`, derived from the fields of its serialised default (integers and
/// numbers), titled with the topic.
pub fn json_schema<T: Serialize + Default>(topic: &str) -> serde_json::Value {
    let sample = serde_json::to_value(T::default()).expect("samples serialise");
    let mut properties = serde_json::Map::new();
    for (name, value) in sample.as_object().expect("samples are structs") {
        let ty = if value.is_f64() { "number" } else { "integer" };
        properties.insert(name.clone(), serde_json::json!({ "type": ty }));
    }
    serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": format!("finstack {topic}"),
        "type": "object",
        "properties": properties,
    })
}

struct Channel<T: Recordable> {
    sub: TopicSubscriber<T>,
    id: u16,
}

struct StealChannel {
    core: usize,
    id: u16,
    start_ns: u64,
    last_ns: u64,
    seq: u64,
}

/// One fin's four subscriptions and its trajectory file.
struct FinRecording {
    id: u32,
    state: Channel<StateSample>,
    command: Channel<CommandSample>,
    valve: Channel<ValveSample>,
    telemetry: Channel<TelemetrySample>,
    trajectory: CommitFile,
    trajectory_path: PathBuf,
    /// The file relative to the run directory.
    trajectory_name: String,
    rows: u64,
    /// `rows` as of the last trajectory commit.
    committed_rows: u64,
    unwritten_rows: u64,
    /// Which telemetry publishers are the fin's controller: only theirs become rows.
    controllers: crate::origin::Origins,
    /// Telemetry samples of any other publisher.
    foreign_telemetry: u64,
}

/// The logger: each fin's four subscriptions and trajectory file, the sentinels' stalls and
/// the MCAP writer.
pub struct Recorder {
    fins: Vec<FinRecording>,
    /// One per core the stack uses: its sentinel's stalls.
    stalls: Vec<Channel<StallSample>>,
    /// One per core the stack uses: (core, MCAP channel, the steal time at the start, the
    /// last sample's, samples written).
    steal: Vec<StealChannel>,
    mcap: mcap::Writer<SharedFile>,
    mcap_file: SharedFile,
    mcap_path: PathBuf,
    report_path: PathBuf,
    epoch_offset_ns: u64,
    report: LoggerReport,
    /// `report.topics` as of the last MCAP commit: what the file holds.
    committed_topics: BTreeMap<String, Vec<SourceCounts>>,
    /// Whether the report could not be written (reported once).
    report_failed: bool,
}

/// A file written in commits. Bytes written to it are kept in memory; [`CommitFile::commit`]
/// puts them on disk in one positioned write at the end of what was committed before,
/// followed by `tail`, bytes that make the file complete as it stands (for an MCAP: DataEnd,
/// Footer, magic) and that the next commit overwrites. After a failed commit the file is cut
/// back to its last commit (plus the tail), and every later write is discarded.
pub struct CommitFile {
    file: File,
    committed: u64,
    pending: Vec<u8>,
    tail: Vec<u8>,
    scratch: Vec<u8>,
    failed: Option<String>,
    closed: bool,
}

impl CommitFile {
    /// Creates (truncates) `path`; `tail` is appended at every commit.
    pub fn create(path: &Path, tail: Vec<u8>) -> io::Result<Self> {
        let file = File::options().read(true).write(true).create(true).truncate(true).open(path)?;
        Ok(Self { file, committed: 0, pending: Vec::new(), tail, scratch: Vec::new(), failed: None, closed: false })
    }

    /// Bytes committed plus pending: the offset of the next byte written.
    pub fn position(&self) -> u64 {
        self.committed + self.pending.len() as u64
    }

    /// The first error, if a commit failed.
    pub fn failed(&self) -> Option<&str> {
        self.failed.as_deref()
    }

    /// Puts the pending bytes and the tail on disk (one `pwrite`).
    pub fn commit(&mut self) -> io::Result<()> {
        self.commit_with_tail(true)
    }

    /// The last commit: the pending bytes without a tail (the writer wrote its own end);
    /// later writes are discarded.
    pub fn commit_final(&mut self) -> io::Result<()> {
        let r = self.commit_with_tail(false);
        self.closed = true;
        r
    }

    fn commit_with_tail(&mut self, with_tail: bool) -> io::Result<()> {
        if let Some(e) = &self.failed {
            return Err(io::Error::other(e.clone()));
        }
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.pending);
        if with_tail {
            self.scratch.extend_from_slice(&self.tail);
        }
        let result = self.file.write_all_at(&self.scratch, self.committed).and_then(|()| {
            let end = self.committed + self.scratch.len() as u64;
            // a final end shorter than the interim one it replaces: cut what is left of it
            if self.file.metadata()?.len() > end {
                self.file.set_len(end)?;
            }
            Ok(())
        });
        match result {
            Ok(()) => {
                self.committed += self.pending.len() as u64;
                self.pending.clear();
                Ok(())
            }
            Err(e) => {
                // Back to the last commit: cutting frees the blocks the failed write took, so
                // the previous tail fits again.
                let _ = self.file.set_len(self.committed);
                let _ = self.file.write_all_at(&self.tail, self.committed);
                self.pending = Vec::new();
                self.failed = Some(e.to_string());
                Err(e)
            }
        }
    }
}

impl Write for CommitFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.failed.is_none() && !self.closed {
            self.pending.extend_from_slice(buf);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// A [`CommitFile`] shared between the MCAP writer (which owns its sink) and the recorder
/// (which commits it).
#[derive(Clone)]
pub struct SharedFile(Rc<RefCell<CommitFile>>);

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0.borrow_mut().write(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// Only reports the position (the MCAP writer is built with `disable_seeking`).
impl Seek for SharedFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        match pos {
            SeekFrom::Current(0) => Ok(self.0.borrow().position()),
            _ => Err(io::Error::new(io::ErrorKind::Unsupported, "the MCAP sink does not seek")),
        }
    }
}

/// The bytes that end an MCAP data section without a summary: DataEnd (no CRC), a Footer
/// whose summary offsets are 0, and the closing magic. Made by the mcap crate (an empty
/// file with no summary, minus its magic and header record).
pub fn mcap_end_without_summary() -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .use_chunks(false)
        .emit_summary_records(false)
        .emit_summary_offsets(false)
        .calculate_data_section_crc(false)
        .create(io::Cursor::new(Vec::new()))
        .expect("in-memory MCAP");
    w.finish().expect("in-memory MCAP");
    let bytes = w.into_inner().into_inner();
    // magic, then the header record: opcode (1 byte), length (u64 LE), body
    let m = mcap::MAGIC.len();
    let len = u64::from_le_bytes(bytes[m + 1..m + 9].try_into().expect("8 bytes"));
    bytes[m + 9 + len as usize..].to_vec()
}

/// Whether `bytes` is a finished MCAP file (magic at both ends and a readable footer).
pub fn is_finished_mcap(bytes: &[u8]) -> bool {
    mcap::read::footer(bytes).is_ok()
}

/// Makes the MCAP file at `path` a finished file again when it is not (a logger killed in
/// the middle of a checkpoint's write, or an older logger's open chunk): the messages of
/// every complete chunk are re-written into a finished file that replaces it. Returns the
/// number of messages kept, or `None` when the file was already finished.
pub fn repair_segment(path: &Path) -> io::Result<Option<u64>> {
    let bytes = std::fs::read(path)?;
    if is_finished_mcap(&bytes) {
        return Ok(None);
    }
    let tmp = path.with_extension("mcap.repair");
    let mut w = mcap::WriteOptions::new()
        .profile("")
        .library("finstack (repaired)")
        .create(io::BufWriter::new(File::create(&tmp)?))
        .map_err(io::Error::other)?;
    let mut channels: BTreeMap<u16, u16> = BTreeMap::new();
    let mut kept = 0u64;
    if let Ok(stream) = mcap::MessageStream::new(&bytes) {
        for msg in stream.map_while(Result::ok) {
            let id = match channels.get(&msg.channel.id) {
                Some(id) => *id,
                None => {
                    let schema_id = match &msg.channel.schema {
                        Some(s) => w.add_schema(&s.name, &s.encoding, &s.data).map_err(io::Error::other)?,
                        None => 0,
                    };
                    let id = w
                        .add_channel(
                            schema_id,
                            &msg.channel.topic,
                            &msg.channel.message_encoding,
                            &msg.channel.metadata,
                        )
                        .map_err(io::Error::other)?;
                    channels.insert(msg.channel.id, id);
                    id
                }
            };
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: msg.sequence,
                log_time: msg.log_time,
                publish_time: msg.publish_time,
            };
            w.write_to_known_channel(&header, &msg.data).map_err(io::Error::other)?;
            kept += 1;
        }
    }
    w.finish().map_err(io::Error::other)?;
    w.into_inner().flush()?;
    std::fs::rename(&tmp, path)?;
    Ok(Some(kept))
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> RecorderError {
    RecorderError::Write { path: path.to_path_buf(), detail: e.to_string() }
}

/// UNIX-epoch time minus CLOCK_MONOTONIC, ns: converts monotonic stamps to wall time.
pub fn epoch_offset_ns() -> u64 {
    let wall = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    wall.saturating_sub(now_ns())
}

/// The file name of `stem.ext` in segment `n`: `stem.ext` for 0, `stem.n.ext` after that.
pub fn segment_file(stem: &str, ext: &str, n: u32) -> String {
    if n == 0 {
        format!("{stem}.{ext}")
    } else {
        format!("{stem}.{n}.{ext}")
    }
}

/// The first segment number whose recording does not exist yet in `dir`.
pub fn next_segment(dir: &Path) -> u32 {
    (0..).find(|n| !dir.join(segment_file("recording", "mcap", *n)).exists()).unwrap_or(0)
}

impl Recorder {
    /// Opens the four subscriptions of each fin of `fins` (all without a listener: the
    /// logger drains on its own timer) and those of the sentinels of `cores`, and creates the
    /// next segment's files in `dir`: `recording.mcap` and `trajectory.csv` for the first
    /// logger of a run, `recording.<n>.mcap` and `trajectory.<n>.csv` for a restarted one;
    /// for several fins each fin's trajectory is `fins/<id>/trajectory[.<n>].csv`.
    pub fn new(
        ipc: &Ipc,
        dir: &Path,
        rt: Option<finstack_rt::RtReport>,
        fins: &[u32],
        cores: &[usize],
    ) -> Result<Self, RecorderError> {
        std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e))?;
        let segment = next_segment(dir);
        for n in 0..segment {
            let path = dir.join(segment_file("recording", "mcap", n));
            match repair_segment(&path) {
                Ok(Some(kept)) => {
                    eprintln!("fin-logger: {} was not a finished MCAP: repaired, {kept} messages kept", path.display())
                }
                Ok(None) => {}
                Err(e) => eprintln!("fin-logger: warning: could not repair {}: {e}", path.display()),
            }
        }
        let mcap_path = dir.join(segment_file("recording", "mcap", segment));
        let mcap_file = SharedFile(Rc::new(RefCell::new(
            CommitFile::create(&mcap_path, mcap_end_without_summary()).map_err(|e| write_err(&mcap_path, e))?,
        )));
        // One chunk per checkpoint (chunk_size None), held in memory until then
        // (disable_seeking): the file on disk changes only at a commit.
        let mut mcap = mcap::WriteOptions::new()
            .chunk_size(None)
            .disable_seeking(true)
            .profile("")
            .library("finstack")
            .create(mcap_file.clone())
            .map_err(|e| write_err(&mcap_path, e))?;
        // One schema per topic, one channel per fin and topic.
        let mut schemas: BTreeMap<&str, u16> = BTreeMap::new();
        let mut open = |path: String, topic: &'static str, schema: serde_json::Value| {
            let schema_id = match schemas.get(topic) {
                Some(&id) => id,
                None => {
                    let name = format!("finstack.{topic}");
                    let id = mcap
                        .add_schema(&name, "jsonschema", schema.to_string().as_bytes())
                        .map_err(|e| write_err(&mcap_path, e))?;
                    schemas.insert(topic, id);
                    id
                }
            };
            mcap.add_channel(schema_id, &path, "json", &BTreeMap::new()).map_err(|e| write_err(&mcap_path, e))
        };
        let buf = MAX_SUBSCRIBER_BUFFER;
        let several = fins.len() > 1;
        let mut recordings = Vec::new();
        for &fin in fins {
            let fin_path = |topic: &str| fin_channel(fin, topic);
            let state = open(fin_path(StateSample::TOPIC), StateSample::TOPIC, json_schema::<StateSample>("state"))?;
            let command =
                open(fin_path(CommandSample::TOPIC), CommandSample::TOPIC, json_schema::<CommandSample>("command"))?;
            let valve = open(fin_path(ValveSample::TOPIC), ValveSample::TOPIC, json_schema::<ValveSample>("valve"))?;
            let telemetry = open(
                fin_path(TelemetrySample::TOPIC),
                TelemetrySample::TOPIC,
                json_schema::<TelemetrySample>("telemetry"),
            )?;
            let name = segment_file("trajectory", "csv", segment);
            let trajectory_name = if several { format!("fins/{fin}/{name}") } else { name };
            let trajectory_path = dir.join(&trajectory_name);
            if let Some(parent) = trajectory_path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| write_err(parent, e))?;
            }
            let mut trajectory =
                CommitFile::create(&trajectory_path, Vec::new()).map_err(|e| write_err(&trajectory_path, e))?;
            writeln!(trajectory, "{TRAJECTORY_HEADER}").map_err(|e| write_err(&trajectory_path, e))?;
            recordings.push(FinRecording {
                id: fin,
                state: Channel { sub: ipc.quiet_subscriber_at(fin, buf)?, id: state },
                command: Channel { sub: ipc.quiet_subscriber_at(fin, buf)?, id: command },
                valve: Channel { sub: ipc.quiet_subscriber_at(fin, buf)?, id: valve },
                telemetry: Channel { sub: ipc.quiet_subscriber_at(fin, buf)?, id: telemetry },
                trajectory,
                trajectory_path,
                trajectory_name,
                rows: 0,
                committed_rows: 0,
                unwritten_rows: 0,
                controllers: crate::origin::Origins::new(fin, crate::origin::Sender::Controller),
                foreign_telemetry: 0,
            });
        }
        let steal_now = finstack_rt::platform::steal_ns_per_cpu();
        let mut stalls = Vec::new();
        let mut steal = Vec::new();
        for &core in cores {
            let id = open(format!("/host/{core}/stall"), "stall", json_schema::<StallSample>("stall"))?;
            stalls.push(Channel { sub: ipc.quiet_subscriber_at(core as u32, MAX_SUBSCRIBER_BUFFER)?, id });
            let id = open(format!("/host/{core}/steal"), "steal", json_schema::<StealSample>("steal"))?;
            let start_ns = steal_now.get(&core).copied().unwrap_or(0);
            steal.push(StealChannel { core, id, start_ns, last_ns: start_ns, seq: 0 });
        }
        let trajectory = recordings.first().map(|r| r.trajectory_name.clone()).unwrap_or_default();
        let mut recorder = Self {
            fins: recordings,
            stalls,
            steal,
            mcap,
            mcap_file,
            mcap_path,
            report_path: dir.join(segment_file("logger", "json", segment)),
            epoch_offset_ns: epoch_offset_ns(),
            report: LoggerReport {
                rt,
                segment,
                recording: segment_file("recording", "mcap", segment),
                trajectory,
                ..LoggerReport::default()
            },
            committed_topics: BTreeMap::new(),
            report_failed: false,
        };
        recorder.sync_trajectory_report();
        Ok(recorder)
    }

    /// Copies each fin's trajectory counts into the report.
    fn sync_trajectory_report(&mut self) {
        let r = &mut self.report;
        r.trajectory_rows = self.fins.iter().map(|f| f.rows).sum();
        r.unwritten_trajectory_rows = self.fins.iter().map(|f| f.unwritten_rows).sum();
        r.foreign_telemetry = self.fins.iter().map(|f| f.foreign_telemetry).sum();
        if self.fins.len() > 1 {
            r.fins = self
                .fins
                .iter()
                .map(|f| FinTrajectoryFile {
                    id: f.id,
                    trajectory: f.trajectory_name.clone(),
                    trajectory_rows: f.rows,
                    unwritten_trajectory_rows: f.unwritten_rows,
                })
                .collect();
        }
    }

    /// Records until SIGINT/SIGTERM, then drains once more, closes the files and writes the
    /// segment's `logger.json`. Only a failing subscription ends it early; write errors are
    /// reported and counted (see the module documentation).
    pub fn run(mut self) -> Result<LoggerReport, RecorderError> {
        let mut last_checkpoint = std::time::Instant::now();
        let mut last_steal = std::time::Instant::now();
        self.checkpoint();
        while !termination_requested() {
            std::thread::sleep(DRAIN_INTERVAL);
            self.drain_all()?;
            if last_steal.elapsed() >= STEAL_INTERVAL {
                self.record_steal()?;
                last_steal = std::time::Instant::now();
            }
            if last_checkpoint.elapsed() >= CHECKPOINT_INTERVAL {
                self.checkpoint();
                last_checkpoint = std::time::Instant::now();
            }
        }
        self.drain_all()?;
        self.finish()
    }

    /// Commits both files (each a complete file afterwards) and rewrites the report to
    /// match them (atomically). A failure is reported once and ends writing that file.
    pub fn checkpoint(&mut self) {
        if !self.mcap_failed() {
            let flushed = self.mcap.flush().map_err(|e| e.to_string());
            match flushed.and_then(|()| self.mcap_file.0.borrow_mut().commit().map_err(|e| e.to_string())) {
                Ok(()) => self.committed_topics.clone_from(&self.report.topics),
                Err(e) => self.mcap_write_failed(&e),
            }
        }
        self.commit_trajectory(false);
        self.write_report_or_warn();
    }

    fn mcap_failed(&self) -> bool {
        self.mcap_file.0.borrow().failed().is_some()
    }

    /// The recording ends at its last commit: what was counted since then is unwritten.
    fn mcap_write_failed(&mut self, e: &str) {
        report_write_error(&self.mcap_path, e);
        let total = |t: &BTreeMap<String, Vec<SourceCounts>>, topic: &str| -> u64 {
            t.get(topic).map_or(0, |v| v.iter().map(|c| c.recorded).sum())
        };
        for topic in self.report.topics.keys() {
            let n = total(&self.report.topics, topic) - total(&self.committed_topics, topic);
            if n > 0 {
                *self.report.unwritten.entry(topic.clone()).or_default() += n;
            }
        }
        self.report.topics.clone_from(&self.committed_topics);
        self.report.write_errors.push(format!("{}: {e}", self.report.recording));
    }

    fn commit_trajectory(&mut self, last: bool) {
        for f in &mut self.fins {
            if f.trajectory.failed().is_some() {
                continue;
            }
            let r = if last { f.trajectory.commit_final() } else { f.trajectory.commit() };
            match r {
                Ok(()) => f.committed_rows = f.rows,
                Err(e) => {
                    report_write_error(&f.trajectory_path, &e.to_string());
                    f.unwritten_rows += f.rows - f.committed_rows;
                    f.rows = f.committed_rows;
                    self.report.write_errors.push(format!("{}: {e}", f.trajectory_name));
                }
            }
        }
        self.sync_trajectory_report();
    }

    fn write_report_or_warn(&mut self) {
        if let Err(e) = self.write_report() {
            if !self.report_failed {
                eprintln!("fin-logger: {e}{}", filesystem_note(&self.report_path));
            }
            self.report_failed = true;
        }
    }

    /// Writes the report to a temporary file and renames it over `logger.json` (atomic). When
    /// that fails (a full disk has no block for the new file), it overwrites the existing
    /// `logger.json` in place instead: a report of a few KiB fits in the blocks the previous
    /// one holds.
    fn write_report(&self) -> Result<(), RecorderError> {
        let tmp = self.report_path.with_extension("json.tmp");
        let text = serde_json::to_string_pretty(&self.report).expect("report serialises") + "\n";
        match std::fs::write(&tmp, &text).and_then(|()| std::fs::rename(&tmp, &self.report_path)) {
            Ok(()) => Ok(()),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                let in_place = File::options().write(true).open(&self.report_path).and_then(|f| {
                    f.write_all_at(text.as_bytes(), 0)?;
                    f.set_len(text.len() as u64)
                });
                in_place.map_err(|e2| write_err(&self.report_path, format!("{e}; in place: {e2}")))
            }
        }
    }

    /// Records each stack core's steal time since the start (`host/<core>/steal`).
    pub fn record_steal(&mut self) -> Result<(), RecorderError> {
        if self.mcap_failed() || self.steal.is_empty() {
            return Ok(());
        }
        let now = finstack_rt::platform::steal_ns_per_cpu();
        let stamp = now_ns();
        for ch in &mut self.steal {
            let Some(&total) = now.get(&ch.core) else { continue };
            let sample = StealSample {
                seq: ch.seq,
                sample_ns: stamp,
                steal_ns: total.saturating_sub(ch.start_ns),
                interval_steal_ns: total.saturating_sub(ch.last_ns),
                core: ch.core as u32,
                source_id: ch.core as u32,
            };
            let header = mcap::records::MessageHeader {
                channel_id: ch.id,
                sequence: ch.seq as u32,
                log_time: stamp + self.epoch_offset_ns,
                publish_time: stamp + self.epoch_offset_ns,
            };
            let data = encode_message(&sample);
            self.mcap.write_to_known_channel(&header, &data).map_err(|e| write_err(&self.mcap_path, e))?;
            // counted like a topic, so that logger.json says what the file holds
            let counts = self.report.topics.entry("steal".to_string()).or_default();
            // one "publisher" per core and logger segment: a restarted logger counts afresh
            let publisher = format!("proc-stat-cpu{}-segment{}", ch.core, self.report.segment);
            let i = match counts.iter().position(|c| c.publisher == publisher) {
                Some(i) => i,
                None => {
                    let first = SourceCounts {
                        source_id: sample.source_id,
                        publisher,
                        first_seq: sample.seq,
                        first_stamp_ns: stamp,
                        ..SourceCounts::default()
                    };
                    counts.push(first);
                    counts.len() - 1
                }
            };
            counts[i].recorded += 1;
            counts[i].last_seq = sample.seq;
            counts[i].last_stamp_ns = stamp;
            ch.seq += 1;
            ch.last_ns = total;
        }
        Ok(())
    }

    /// Drains every topic of every fin once, and the sentinels' stalls.
    pub fn drain_all(&mut self) -> Result<(), RecorderError> {
        let offset = self.epoch_offset_ns;
        let writing = !self.mcap_failed();
        let Self { fins, stalls, mcap, mcap_path, report, .. } = self;
        let mut out = Sink { mcap, mcap_path, report, epoch_offset_ns: offset, writing };
        for stall in stalls.iter_mut() {
            drain_channel(stall, &mut out, |_, _, _| {})?;
        }
        for f in fins.iter_mut() {
            drain_channel(&mut f.state, &mut out, |_, _, _| {})?;
            drain_channel(&mut f.command, &mut out, |_, _, _| {})?;
            drain_channel(&mut f.valve, &mut out, |_, _, _| {})?;
            let writing_rows = f.trajectory.failed().is_none();
            let (trajectory, rows, unwritten) = (&mut f.trajectory, &mut f.rows, &mut f.unwritten_rows);
            let (controllers, foreign) = (&mut f.controllers, &mut f.foreign_telemetry);
            drain_channel(&mut f.telemetry, &mut out, |sub, origin, t: &TelemetrySample| {
                if !controllers.admits(origin, sub) {
                    *foreign += 1;
                } else if writing_rows {
                    // in memory until the commit: cannot fail
                    let _ = finstack_data::trajectory::write_row(trajectory, &t.trajectory_row());
                    *rows += 1;
                } else {
                    *unwritten += 1;
                }
            })?;
        }
        self.sync_trajectory_report();
        Ok(())
    }

    /// Closes the files (the MCAP with its full summary), writes the report; returns it. Only
    /// a report that cannot be written is an error.
    pub fn finish(mut self) -> Result<LoggerReport, RecorderError> {
        if !self.mcap_failed() {
            let finished = self.mcap.finish().map_err(|e| e.to_string());
            match finished.and_then(|_| self.mcap_file.0.borrow_mut().commit_final().map_err(|e| e.to_string())) {
                Ok(()) => self.committed_topics.clone_from(&self.report.topics),
                Err(e) => self.mcap_write_failed(&e),
            }
        }
        self.commit_trajectory(true);
        self.report.finished = true;
        self.write_report().inspect_err(|e| eprintln!("fin-logger: {e}{}", filesystem_note(&self.report_path)))?;
        Ok(self.report)
    }
}

/// The one stderr line of a write failure: the file, the error and its filesystem.
fn report_write_error(path: &Path, e: &str) {
    eprintln!(
        "fin-logger: writing {} failed: {e}{}; that file stops here (complete up to its last checkpoint), \
         the logger keeps draining and counts what it cannot write",
        path.display(),
        filesystem_note(path)
    );
}

/// ` (filesystem of DIR: N KiB free)`, from statvfs(3) of the file's directory.
fn filesystem_note(path: &Path) -> String {
    let dir = path.parent().unwrap_or(Path::new("."));
    let Ok(st) = rustix::fs::statvfs(dir) else { return String::new() };
    let free = st.f_bavail * st.f_frsize;
    let total = st.f_blocks * st.f_frsize;
    format!(" (filesystem of {}: {} of {} KiB free)", dir.display(), free / 1024, total / 1024)
}

/// Where drained samples go.
struct Sink<'a> {
    mcap: &'a mut mcap::Writer<SharedFile>,
    mcap_path: &'a Path,
    report: &'a mut LoggerReport,
    epoch_offset_ns: u64,
    /// false once writing the recording failed: samples are only counted as unwritten.
    writing: bool,
}

/// Records every sample waiting on `ch`, and hands each recorded one to `also` with its
/// subscriber and publisher.
fn drain_channel<T: Recordable>(
    ch: &mut Channel<T>,
    out: &mut Sink<'_>,
    mut also: impl FnMut(&TopicSubscriber<T>, PublisherId, &T),
) -> Result<(), RecorderError> {
    let mut result = Ok(());
    let Sink { mcap, mcap_path, report, epoch_offset_ns, writing } = out;
    if !*writing {
        let mut n = 0u64;
        let sub = &ch.sub;
        sub.drain_with_origin(|publisher, sample| {
            n += 1;
            also(sub, publisher, &sample);
        })?;
        if n > 0 {
            *report.unwritten.entry(T::TOPIC.to_string()).or_default() += n;
        }
        return Ok(());
    }
    let topic_counts = report.topics.entry(T::TOPIC.to_string()).or_default();
    let sub = &ch.sub;
    sub.drain_with_origin(|origin, sample| {
        if result.is_err() {
            return;
        }
        let publisher = origin.to_string();
        let idx = match topic_counts.iter().position(|c| c.publisher == publisher) {
            Some(i) => i,
            None => {
                topic_counts.push(SourceCounts { source_id: sample.source_id(), publisher, ..Default::default() });
                topic_counts.len() - 1
            }
        };
        let counts = &mut topic_counts[idx];
        let seq = sample.seq();
        if counts.recorded == 0 {
            counts.first_seq = seq;
            counts.first_stamp_ns = sample.stamp_ns();
        } else if seq > counts.last_seq + 1 {
            counts.lost += seq - counts.last_seq - 1;
        } else if seq <= counts.last_seq {
            counts.out_of_order += 1;
        }
        counts.recorded += 1;
        counts.last_seq = seq;
        counts.last_stamp_ns = sample.stamp_ns();
        let header = mcap::records::MessageHeader {
            channel_id: ch.id,
            sequence: seq as u32,
            log_time: now_ns() + *epoch_offset_ns,
            publish_time: sample.stamp_ns() + *epoch_offset_ns,
        };
        let data = encode_message(&sample);
        // in memory until the checkpoint (the sink only fails at a commit)
        result = mcap.write_to_known_channel(&header, &data).map_err(|e| write_err(mcap_path, e));
        if result.is_ok() {
            also(sub, origin, &sample);
        }
    })?;
    // a topic that has had no sample (a core without a sentinel) is not in the report
    if report.topics.get(T::TOPIC).is_some_and(Vec::is_empty) {
        report.topics.remove(T::TOPIC);
    }
    result
}

/// One recorded message: the topic (last component of the channel, e.g. `telemetry`) and its
/// JSON payload.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// `state`, `command`, `valve` or `telemetry`.
    pub topic: String,
    /// The fin of a `/fin/<id>/<topic>` channel (`None` for the host's channels).
    pub fin: Option<u32>,
    /// The sample as recorded.
    pub value: serde_json::Value,
}

impl RecordedMessage {
    /// An unsigned integer field (0 when absent).
    pub fn u64(&self, field: &str) -> u64 {
        self.value.get(field).and_then(serde_json::Value::as_u64).unwrap_or(0)
    }
}

/// Every message of the MCAP file at `path`, in file order. Reading stops at the first
/// unreadable record (the partial chunk of a logger killed during a checkpoint's write). A
/// missing or unreadable file gives nothing.
pub fn read_recording(path: &Path) -> Vec<RecordedMessage> {
    let mut all = Vec::new();
    for_each_message(path, &|_| true, &mut |m| all.push(m));
    all
}

/// Calls `f` with each message of the MCAP file at `path` whose channel topic `keep` admits,
/// in file order, as [`read_recording`] reads them. The file is mapped, not read into memory,
/// and a payload is parsed only for a channel `keep` admits: a long run's recording of many
/// fins (GBs) is scanned in the memory of what `f` keeps.
fn for_each_message(path: &Path, keep: &dyn Fn(&str) -> bool, f: &mut dyn FnMut(RecordedMessage)) {
    let Ok(file) = std::fs::File::open(path) else { return };
    // SAFETY: a recording is read after its logger has stopped writing it (the run's merge,
    // the bench, the tests); a file truncated while mapped would fault, not be misread.
    let Ok(bytes) = (unsafe { memmap2::Mmap::map(&file) }) else { return };
    let Ok(stream) = mcap::MessageStream::new(&bytes) else { return };
    for msg in stream.map_while(Result::ok) {
        let channel = &msg.channel.topic;
        if !keep(channel) {
            continue;
        }
        let topic = channel.rsplit('/').next().unwrap_or_default().to_string();
        let fin = channel.strip_prefix("/fin/").and_then(|r| r.split('/').next()).and_then(|id| id.parse().ok());
        if let Ok(value) = serde_json::from_slice(&msg.data) {
            f(RecordedMessage { topic, fin, value });
        }
    }
}

/// The recording files of a run directory, segment 0 first: `recording.mcap`,
/// `recording.1.mcap`, … (every segment that exists, up to the first missing number).
pub fn recording_segments(dir: &Path) -> Vec<PathBuf> {
    (0..).map(|n| dir.join(segment_file("recording", "mcap", n))).take_while(|p| p.is_file()).collect()
}

/// Every message of every segment of the run in `dir`, segment by segment in file order. A
/// sample that two segments both hold (a restarted logger is handed the last sample of
/// each topic again) appears twice.
pub fn read_run_recording(dir: &Path) -> Vec<RecordedMessage> {
    let mut all = Vec::new();
    for_each_recorded(dir, |_| true, |m| all.push(m));
    all
}

/// Calls `f` with every message of the run in `dir` (every segment, in the order of
/// [`read_run_recording`]) on a channel whose MCAP topic (`/fin/<id>/<topic>`,
/// `/host/<core>/<topic>`) `keep` admits; the others are skipped unparsed.
pub fn for_each_recorded(dir: &Path, keep: impl Fn(&str) -> bool, mut f: impl FnMut(RecordedMessage)) {
    for path in recording_segments(dir) {
        for_each_message(&path, &keep, &mut f);
    }
}
