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
use std::io::Write;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Duration;

use std::os::unix::fs::FileExt;

use finstack_data::recording::{next_segment, segment_file};
use finstack_data::trajectory::TRAJECTORY_HEADER;
use finstack_rt::{now_ns, termination_requested};
use finstack_wire::ipc::{Ipc, PublisherId, TopicSample, TopicSubscriber, MAX_SUBSCRIBER_BUFFER};
use finstack_wire::recording::{encode_message, epoch_offset_ns, fin_channel, json_schema, Recordable, StealSample};
use finstack_wire::samples::{CommandSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample};

mod commit_file;
mod report;
pub use commit_file::{mcap_end_without_summary, repair_segment, CommitFile, SharedFile};
pub use report::{FinTrajectoryFile, LoggerReport, RecorderError, SourceCounts};

/// Longest time between two drains.
pub const DRAIN_INTERVAL: Duration = Duration::from_millis(10);
/// How often the files are flushed and `logger.json` rewritten: a SIGKILLed logger loses at
/// most this much, and its report still matches exactly what its files hold.
pub const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(250);

/// How often the steal time is sampled.
pub const STEAL_INTERVAL: Duration = Duration::from_secs(1);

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

/// One fin's five subscriptions and its trajectory file.
struct FinRecording {
    id: u32,
    state: Channel<StateSample>,
    command: Channel<CommandSample>,
    valve: Channel<ValveSample>,
    telemetry: Channel<TelemetrySample>,
    /// The controller's live-parameter changes.
    params: Channel<ParamSample>,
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

fn write_err(path: &Path, e: impl std::fmt::Display) -> RecorderError {
    RecorderError::Write { path: path.to_path_buf(), detail: e.to_string() }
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
            let params = open(fin_path(ParamSample::TOPIC), ParamSample::TOPIC, json_schema::<ParamSample>("params"))?;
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
                params: Channel { sub: ipc.quiet_subscriber_at(fin, buf)?, id: params },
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
            drain_channel(&mut f.params, &mut out, |_, _, _| {})?;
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
