//! `fin-logger`: records every sample of every topic of one fin (DESIGN.md §2, §6).
//!
//! It is an ordinary subscriber with a deep buffer ([`crate::ipc::MAX_SUBSCRIBER_BUFFER`]
//! samples per topic) that wakes on the telemetry event (at most every
//! [`DRAIN_INTERVAL`]) and drains all four topics, so nothing is lost at 100 Hz or 1 kHz;
//! safe overflow means a slow logger can never block a publisher. It writes
//!
//! - `trajectory.csv` from the telemetry (the same rows `finstack sim` writes);
//! - `recording.mcap`: one JSON-encoded channel per topic with a JSON schema, log time =
//!   receive time and publish time = the sample's own timestamp (both as UNIX-epoch ns), so
//!   Foxglove and PlotJuggler open it as is;
//! - `logger.json`: per topic and source, samples recorded and gaps in the sequence numbers.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::ipc::{Ipc, IpcError, TopicSample, TopicSubscriber, MAX_SUBSCRIBER_BUFFER};
use crate::rt::{now_ns, termination_requested};
use crate::samples::{CommandSample, StateSample, TelemetrySample, ValveSample};
use crate::trajectory::TRAJECTORY_HEADER;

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
    pub rt: Option<crate::rt::RtReport>,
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

/// A JSON schema for `T`, derived from the fields of its serialised default (integers and
/// numbers), titled with the topic.
pub fn json_schema<T: Recordable>() -> serde_json::Value {
    let sample = serde_json::to_value(T::default()).expect("samples serialise");
    let mut properties = serde_json::Map::new();
    for (name, value) in sample.as_object().expect("samples are structs") {
        let ty = if value.is_f64() { "number" } else { "integer" };
        properties.insert(name.clone(), serde_json::json!({ "type": ty }));
    }
    serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": format!("finstack {}", T::TOPIC),
        "type": "object",
        "properties": properties,
    })
}

struct Channel<T: Recordable> {
    sub: TopicSubscriber<T>,
    id: u16,
}

/// The logger: four subscriptions, the MCAP writer and the trajectory file.
pub struct Recorder {
    state: Channel<StateSample>,
    command: Channel<CommandSample>,
    valve: Channel<ValveSample>,
    telemetry: Channel<TelemetrySample>,
    mcap: mcap::Writer<BufWriter<File>>,
    mcap_path: PathBuf,
    trajectory: BufWriter<File>,
    trajectory_path: PathBuf,
    report_path: PathBuf,
    epoch_offset_ns: u64,
    report: LoggerReport,
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> RecorderError {
    RecorderError::Write { path: path.to_path_buf(), detail: e.to_string() }
}

/// UNIX-epoch time minus CLOCK_MONOTONIC, ns: converts monotonic stamps to wall time.
fn epoch_offset_ns() -> u64 {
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
    /// Opens the four subscriptions and creates the next segment's files in `dir`:
    /// `recording.mcap` and `trajectory.csv` for the first logger of a run,
    /// `recording.<n>.mcap` and `trajectory.<n>.csv` for a restarted one.
    pub fn new(ipc: &Ipc, dir: &Path, rt: Option<crate::rt::RtReport>) -> Result<Self, RecorderError> {
        std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e))?;
        let segment = next_segment(dir);
        let mcap_path = dir.join(segment_file("recording", "mcap", segment));
        let file = File::create(&mcap_path).map_err(|e| write_err(&mcap_path, e))?;
        // One chunk per checkpoint (chunk_size None): nothing reaches the file between
        // checkpoints, so a killed logger's files hold exactly what its report says.
        let mut mcap = mcap::WriteOptions::new()
            .chunk_size(None)
            .profile("")
            .library("finstack")
            .create(BufWriter::new(file))
            .map_err(|e| write_err(&mcap_path, e))?;
        let fin = ipc.fin_id();
        let channel_id = |mcap: &mut mcap::Writer<BufWriter<File>>, topic: &str, schema: serde_json::Value| {
            let name = format!("finstack.{topic}");
            let schema_id = mcap.add_schema(&name, "jsonschema", schema.to_string().as_bytes())?;
            let full = format!("/fin/{fin}/{topic}");
            mcap.add_channel(schema_id, &full, "json", &BTreeMap::new())
        };
        let mut open = |topic: &str, schema| channel_id(&mut mcap, topic, schema).map_err(|e| write_err(&mcap_path, e));
        let state_id = open(StateSample::TOPIC, json_schema::<StateSample>())?;
        let command_id = open(CommandSample::TOPIC, json_schema::<CommandSample>())?;
        let valve_id = open(ValveSample::TOPIC, json_schema::<ValveSample>())?;
        let tel_id = open(TelemetrySample::TOPIC, json_schema::<TelemetrySample>())?;
        let trajectory_path = dir.join(segment_file("trajectory", "csv", segment));
        let mut trajectory =
            BufWriter::new(File::create(&trajectory_path).map_err(|e| write_err(&trajectory_path, e))?);
        writeln!(trajectory, "{TRAJECTORY_HEADER}").map_err(|e| write_err(&trajectory_path, e))?;
        let buf = MAX_SUBSCRIBER_BUFFER;
        Ok(Self {
            state: Channel { sub: ipc.subscriber(buf)?, id: state_id },
            command: Channel { sub: ipc.subscriber(buf)?, id: command_id },
            valve: Channel { sub: ipc.subscriber(buf)?, id: valve_id },
            telemetry: Channel { sub: ipc.subscriber(buf)?, id: tel_id },
            mcap,
            mcap_path,
            trajectory,
            trajectory_path,
            report_path: dir.join(segment_file("logger", "json", segment)),
            epoch_offset_ns: epoch_offset_ns(),
            report: LoggerReport {
                rt,
                segment,
                recording: segment_file("recording", "mcap", segment),
                trajectory: segment_file("trajectory", "csv", segment),
                ..LoggerReport::default()
            },
        })
    }

    /// Records until SIGINT/SIGTERM, then drains once more, closes the files and writes the
    /// segment's `logger.json`.
    pub fn run(mut self) -> Result<LoggerReport, RecorderError> {
        let mut last_checkpoint = std::time::Instant::now();
        self.checkpoint()?;
        while !termination_requested() {
            self.telemetry.sub.wait(DRAIN_INTERVAL)?;
            self.drain_all()?;
            if last_checkpoint.elapsed() >= CHECKPOINT_INTERVAL {
                self.checkpoint()?;
                last_checkpoint = std::time::Instant::now();
            }
        }
        self.drain_all()?;
        self.finish()
    }

    /// Flushes both files and rewrites the report to match them (atomically).
    pub fn checkpoint(&mut self) -> Result<(), RecorderError> {
        self.mcap.flush().map_err(|e| write_err(&self.mcap_path, e))?;
        self.trajectory.flush().map_err(|e| write_err(&self.trajectory_path, e))?;
        self.write_report()
    }

    fn write_report(&self) -> Result<(), RecorderError> {
        let tmp = self.report_path.with_extension("json.tmp");
        let text = serde_json::to_string_pretty(&self.report).expect("report serialises") + "\n";
        std::fs::write(&tmp, text).map_err(|e| write_err(&tmp, e))?;
        std::fs::rename(&tmp, &self.report_path).map_err(|e| write_err(&self.report_path, e))
    }

    /// Drains every topic once.
    pub fn drain_all(&mut self) -> Result<(), RecorderError> {
        for clear in [self.state.sub.clear_events(), self.command.sub.clear_events(), self.valve.sub.clear_events()] {
            clear?;
        }
        let offset = self.epoch_offset_ns;
        let Self { state, command, valve, telemetry, mcap, mcap_path, trajectory, trajectory_path, report, .. } = self;
        drain_channel(state, mcap, mcap_path, report, offset, |_| Ok(()))?;
        drain_channel(command, mcap, mcap_path, report, offset, |_| Ok(()))?;
        drain_channel(valve, mcap, mcap_path, report, offset, |_| Ok(()))?;
        drain_channel(telemetry, mcap, mcap_path, report, offset, |t: &TelemetrySample| {
            report_row(trajectory, trajectory_path, t)
        })?;
        Ok(())
    }

    /// Flushes and closes the files, writes the report; returns it.
    pub fn finish(mut self) -> Result<LoggerReport, RecorderError> {
        self.mcap.finish().map_err(|e| write_err(&self.mcap_path, e))?;
        self.trajectory.flush().map_err(|e| write_err(&self.trajectory_path, e))?;
        self.write_report()?;
        Ok(self.report)
    }
}

fn report_row(w: &mut BufWriter<File>, path: &Path, t: &TelemetrySample) -> Result<(), RecorderError> {
    t.trajectory_row().write_csv(w).map_err(|e| write_err(path, e))
}

fn drain_channel<T: Recordable>(
    ch: &mut Channel<T>,
    mcap: &mut mcap::Writer<BufWriter<File>>,
    mcap_path: &Path,
    report: &mut LoggerReport,
    epoch_offset_ns: u64,
    mut also: impl FnMut(&T) -> Result<(), RecorderError>,
) -> Result<(), RecorderError> {
    let mut result = Ok(());
    let topic_counts = report.topics.entry(T::TOPIC.to_string()).or_default();
    let mut rows = 0u64;
    ch.sub.drain_with_origin(|publisher, sample| {
        if result.is_err() {
            return;
        }
        let publisher = publisher.to_string();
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
            log_time: now_ns() + epoch_offset_ns,
            publish_time: sample.stamp_ns() + epoch_offset_ns,
        };
        let data = serde_json::to_vec(&sample).expect("samples serialise");
        result = mcap.write_to_known_channel(&header, &data).map_err(|e| write_err(mcap_path, e));
        if result.is_ok() {
            result = also(&sample);
            if T::TOPIC == TelemetrySample::TOPIC {
                rows += 1;
            }
        }
    })?;
    report.trajectory_rows += rows;
    result
}

/// One recorded message: the topic (last component of the channel, e.g. `telemetry`) and its
/// JSON payload.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// `state`, `command`, `valve` or `telemetry`.
    pub topic: String,
    /// The sample as recorded.
    pub value: serde_json::Value,
}

impl RecordedMessage {
    /// An unsigned integer field (0 when absent).
    pub fn u64(&self, field: &str) -> u64 {
        self.value.get(field).and_then(serde_json::Value::as_u64).unwrap_or(0)
    }
}

/// Every message of the MCAP file at `path`, in file order. A SIGKILLed logger leaves its last
/// chunk unfinished: reading stops there. A missing or unreadable file gives nothing.
pub fn read_recording(path: &Path) -> Vec<RecordedMessage> {
    let Ok(bytes) = std::fs::read(path) else { return Vec::new() };
    let Ok(stream) = mcap::MessageStream::new(&bytes) else { return Vec::new() };
    stream
        .map_while(Result::ok)
        .filter_map(|msg| {
            let topic = msg.channel.topic.rsplit('/').next().unwrap_or_default().to_string();
            let value = serde_json::from_slice(&msg.data).ok()?;
            Some(RecordedMessage { topic, value })
        })
        .collect()
}
