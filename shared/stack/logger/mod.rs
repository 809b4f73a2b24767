//! `fin-logger`: records every sample of every topic of the stack's fins (DESIGN.md §2, §6).
//!
//! It is an ordinary subscriber with a deep buffer ([`finstack_wire::ipc::MAX_SUBSCRIBER_BUFFER`]
//! samples per topic) that wakes on its own timer every [`DRAIN_INTERVAL`] (nobody notifies
//! it: the controller's telemetry is sent without an event, which saves its cycle a
//! cross-core wake-up) and drains every fin's seven topics (with the operators' `control` requests and the controller's `control_reply`) and the sentinels' `host/<core>/stall`,
//! so nothing is lost at 100 Hz or 1 kHz; safe overflow means a slow logger can never block a
//! publisher. Once a second it also records each stack core's steal time from `/proc/stat`
//! as `host/<core>/steal`. It writes
//!
//! - `trajectory.csv` from the telemetry of the fin's own controller (the rows `finstack sim`
//!   writes);
//! - `recording.mcap`: one channel per fin and topic, in `[recording] encoding` (ROS 2 CDR
//!   with `ros2msg` schemas by default, or JSON; `finstack_wire::encoding`), in
//!   zstd-compressed chunks, log time = receive time (the drain's: a drain receives every
//!   waiting sample at once) and publish time = the sample's own timestamp (both as
//!   UNIX-epoch ns), so Foxglove and PlotJuggler open it as is;
//! - `logger.json`: per topic and publisher, samples recorded and gaps in the sequence
//!   numbers, and whether the publisher is the topic's own sender or a foreign one.
//!
//! **A finished file at every checkpoint.** Both files are written through a [`CommitFile`]:
//! what the writers produce stays in memory until the checkpoint (every
//! [`CHECKPOINT_INTERVAL`]), which closes the MCAP chunk and puts the chunk plus a complete
//! MCAP end (DataEnd, a Footer without summary, the magic) on disk in one positioned write at
//! the end of the previous chunk, overwriting the previous end. So between two checkpoints
//! the file on disk is a finished MCAP that every standard reader opens (PyPI `mcap`'s
//! `make_reader(f).iter_messages()` reads it linearly: no summary, no index); a SIGKILLed
//! logger loses at most the samples since the last checkpoint, and its `logger.json` (written
//! right after the commit) counts exactly what the file holds. One chunk per checkpoint is
//! also the chunk size: at 1 kHz a chunk holds 1 250 messages of a fin (about 90 KB before
//! zstd), enough for zstd to find the samples' repetition, and a reader decompresses at most
//! a quarter second of the run to reach any message. The last end written, by a clean stop
//! or a rotation, is the crate's full summary with chunk indexes. A kill *during* the one
//! write can leave a partial chunk after the last complete one: the next logger repairs it
//! ([`repair_segment`]) before it starts its own segment.
//!
//! **Rotation.** With `[recording] segment_mb` or `segment_s`, the checkpoint that finds the
//! segment past its size or age finishes it (a clean stop's end, `logger.json` with
//! `rotated`) and goes on in the next segment: `recording.<n>.mcap`, `trajectory.<n>.csv`,
//! `logger.<n>.json`, as a restarted logger would, with nothing lost in between.
//!
//! **No allocation per message.** A drained sample is encoded into one reused buffer and
//! counted in its publisher's entry, found by iceoryx2 id in a small table; the MCAP writer
//! copies it into the open chunk. Only a new publisher (its look-up and entry) and the start
//! of a chunk (the mcap crate's per-chunk state) allocate: `logger.json`'s `drain` counts the
//! allocator calls of the drains against the messages they recorded.
//!
//! **Write errors never stop the logger.** The first failure (ENOSPC on a full disk, EIO…)
//! is reported once on stderr with the file and its filesystem; the file is cut back to its
//! last complete checkpoint (still a finished MCAP / whole CSV rows), writing that file
//! stops, and the logger keeps draining every topic and counting what it could not write
//! (`unwritten`, `unwritten_trajectory_rows`); on exit it still tries to write its report.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use std::os::unix::fs::FileExt;

use finstack_config::{Config, RecordingConfig};
use finstack_data::recording::{next_segment, segment_file};
use finstack_rt::{alloc as rt_alloc, now_ns, termination_requested};
use finstack_wire::encoding;
use finstack_wire::ipc::{Ipc, MAX_SUBSCRIBER_BUFFER};
use finstack_wire::recording::{epoch_offset_ns, Recordable, StealSample};
use finstack_wire::samples::{
    CommandSample, ControlReply, ControlSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};

mod commit_file;
mod drain;
mod report;
mod segment;
pub use commit_file::{mcap_end_without_summary, repair_segment, CommitFile, SharedFile};
pub use report::{DrainCost, FinTrajectoryFile, LoggerReport, RecorderError, SourceCounts};

/// Longest time between two drains.
pub const DRAIN_INTERVAL: Duration = Duration::from_millis(10);
/// How often the files are flushed and `logger.json` rewritten: a SIGKILLed logger loses at
/// most this much, and its report still matches exactly what its files hold.
pub const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(250);

/// How often the steal time is sampled.
pub const STEAL_INTERVAL: Duration = Duration::from_secs(1);

use drain::{drain_channel, Channel, Sink};
use segment::{open_segment, open_trajectory, write_err, Segment, TrajectoryFile};

struct StealChannel {
    core: usize,
    id: u16,
    start_ns: u64,
    last_ns: u64,
    seq: u64,
    /// This segment's counts (one "publisher" per core and segment).
    counts: Option<SourceCounts>,
}

/// One fin's seven subscriptions.
struct FinRecording {
    id: u32,
    state: Channel<StateSample>,
    command: Channel<CommandSample>,
    valve: Channel<ValveSample>,
    telemetry: Channel<TelemetrySample>,
    /// The controller's live-parameter changes.
    params: Channel<ParamSample>,
    /// Operators' requests to the controller (`finstack swap`, `finstack set`, the bridge).
    control: Channel<ControlSample>,
    /// The controller's answers to them.
    control_reply: Channel<ControlReply>,
    trajectory: TrajectoryFile,
    /// Telemetry samples of any other publisher than the fin's controller, this segment.
    foreign_telemetry: u64,
}

/// The logger: each fin's subscriptions and trajectory file, the sentinels' stalls and the
/// current segment's MCAP writer.
pub struct Recorder {
    dir: PathBuf,
    settings: RecordingConfig,
    rt: Option<finstack_rt::RtReport>,
    fins: Vec<FinRecording>,
    /// One per core the stack uses: its sentinel's stalls.
    stalls: Vec<Channel<StallSample>>,
    /// One per core the stack uses: its steal time.
    steal: Vec<StealChannel>,
    seg: Segment,
    epoch_offset_ns: u64,
    /// Every message is encoded into this buffer.
    buf: Vec<u8>,
    /// The drains' allocator calls, over the whole logger.
    drain: DrainCost,
    /// Whether the report could not be written (reported once).
    report_failed: bool,
}

impl Recorder {
    /// Opens the seven subscriptions of each of `cfg`'s fins (all without a listener: the
    /// logger drains on its own timer) and those of the sentinels of its cores, and creates
    /// the next segment's files in `dir`: `recording.mcap` and `trajectory.csv` for the first
    /// logger of a run, `recording.<n>.mcap` and `trajectory.<n>.csv` after a restart or a
    /// rotation; for several fins each fin's trajectory is `fins/<id>/trajectory[.<n>].csv`.
    pub fn new(ipc: &Ipc, dir: &Path, rt: Option<finstack_rt::RtReport>, cfg: &Config) -> Result<Self, RecorderError> {
        std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e))?;
        let n = next_segment(dir);
        for earlier in 0..n {
            let path = dir.join(segment_file("recording", "mcap", earlier));
            match repair_segment(&path) {
                Ok(Some(kept)) => {
                    eprintln!("fin-logger: {} was not a finished MCAP: repaired, {kept} messages kept", path.display())
                }
                Ok(None) => {}
                Err(e) => eprintln!("fin-logger: warning: could not repair {}: {e}", path.display()),
            }
        }
        let fin_ids = cfg.fin_ids();
        let cores = cfg.rt.stack_cores();
        let (seg, ids) = open_segment(dir, n, &cfg.recording, rt.clone(), &fin_ids, &cores)?;
        let buf = MAX_SUBSCRIBER_BUFFER;
        let several = fin_ids.len() > 1;
        let mut fins = Vec::new();
        for (&fin, ids) in fin_ids.iter().zip(&ids.fins) {
            let mut f = FinRecording {
                id: fin,
                state: Channel::new(ipc.quiet_subscriber_at(fin, buf)?, fin, &cfg.controller),
                command: Channel::new(ipc.quiet_subscriber_at(fin, buf)?, fin, &cfg.controller),
                valve: Channel::new(ipc.quiet_subscriber_at(fin, buf)?, fin, &cfg.controller),
                telemetry: Channel::new(ipc.quiet_subscriber_at(fin, buf)?, fin, &cfg.controller),
                params: Channel::new(ipc.quiet_subscriber_at(fin, buf)?, fin, &cfg.controller),
                control: Channel::new(ipc.quiet_subscriber_at(fin, buf)?, fin, &cfg.controller),
                control_reply: Channel::new(ipc.quiet_subscriber_at(fin, buf)?, fin, &cfg.controller),
                trajectory: open_trajectory(dir, fin, n, several)?,
                foreign_telemetry: 0,
            };
            f.set_ids(ids);
            fins.push(f);
        }
        let steal_now = finstack_rt::platform::steal_ns_per_cpu();
        let mut stalls = Vec::new();
        let mut steal = Vec::new();
        for (&core, &[stall, steal_id]) in cores.iter().zip(&ids.cores) {
            let sub = ipc.quiet_subscriber_at(core as u32, MAX_SUBSCRIBER_BUFFER)?;
            let mut ch = Channel::new(sub, core as u32, &cfg.controller);
            ch.id = stall;
            stalls.push(ch);
            let start_ns = steal_now.get(&core).copied().unwrap_or(0);
            steal.push(StealChannel { core, id: steal_id, start_ns, last_ns: start_ns, seq: 0, counts: None });
        }
        let mut recorder = Self {
            dir: dir.to_path_buf(),
            settings: cfg.recording.clone(),
            rt,
            fins,
            stalls,
            steal,
            seg,
            epoch_offset_ns: epoch_offset_ns(),
            buf: Vec::with_capacity(1024),
            drain: DrainCost::default(),
            report_failed: false,
        };
        recorder.sync_report();
        Ok(recorder)
    }

    /// Copies the live counts into the report: each fin's trajectory counts, every channel's
    /// publishers (while the recording is written: after a write failure the report keeps
    /// what the file holds).
    fn sync_report(&mut self) {
        let several = self.fins.len() > 1;
        let r = &mut self.seg.report;
        r.trajectory_rows = self.fins.iter().map(|f| f.trajectory.rows).sum();
        r.unwritten_trajectory_rows = self.fins.iter().map(|f| f.trajectory.unwritten_rows).sum();
        r.foreign_telemetry = self.fins.iter().map(|f| f.foreign_telemetry).sum();
        r.drain = Some(self.drain);
        if several {
            r.fins = self
                .fins
                .iter()
                .map(|f| FinTrajectoryFile {
                    id: f.id,
                    trajectory: f.trajectory.name.clone(),
                    trajectory_rows: f.trajectory.rows,
                    unwritten_trajectory_rows: f.trajectory.unwritten_rows,
                })
                .collect();
        }
        if self.seg.file.0.borrow().failed().is_some() {
            return;
        }
        let mut topics: BTreeMap<String, Vec<SourceCounts>> = BTreeMap::new();
        fn add<T: Recordable>(topics: &mut BTreeMap<String, Vec<SourceCounts>>, ch: &Channel<T>) {
            if !ch.counts.is_empty() {
                topics.entry(T::TOPIC.to_string()).or_default().extend(ch.counts.iter().map(|(_, c)| c.clone()));
            }
        }
        for ch in &self.stalls {
            add(&mut topics, ch);
        }
        for f in &self.fins {
            add(&mut topics, &f.state);
            add(&mut topics, &f.command);
            add(&mut topics, &f.valve);
            add(&mut topics, &f.telemetry);
            add(&mut topics, &f.params);
            add(&mut topics, &f.control);
            add(&mut topics, &f.control_reply);
        }
        for ch in &self.steal {
            if let Some(c) = &ch.counts {
                topics.entry("steal".to_string()).or_default().push(c.clone());
            }
        }
        r.topics = topics;
    }

    /// Records until SIGINT/SIGTERM, then drains once more, closes the files and writes the
    /// segment's `logger.json`. Only a failing subscription ends it early; write errors are
    /// reported and counted (see the module documentation).
    pub fn run(mut self) -> Result<LoggerReport, RecorderError> {
        let mut last_checkpoint = Instant::now();
        let mut last_steal = Instant::now();
        self.checkpoint()?;
        while !termination_requested() {
            std::thread::sleep(DRAIN_INTERVAL);
            self.drain_all()?;
            if last_steal.elapsed() >= STEAL_INTERVAL {
                self.record_steal()?;
                last_steal = Instant::now();
            }
            if last_checkpoint.elapsed() >= CHECKPOINT_INTERVAL {
                self.checkpoint()?;
                last_checkpoint = Instant::now();
            }
        }
        self.drain_all()?;
        self.finish()
    }

    /// Commits both files (each a complete file afterwards) and rewrites the report to
    /// match them (atomically); then, when the segment is past `segment_mb` or `segment_s`,
    /// finishes it and opens the next. A write failure is reported once and ends writing
    /// that file; only failing to create the next segment's files is an error.
    pub fn checkpoint(&mut self) -> Result<(), RecorderError> {
        self.sync_report();
        if !self.mcap_failed() {
            let flushed = self.seg.mcap.flush().map_err(|e| e.to_string());
            match flushed.and_then(|()| self.seg.file.0.borrow_mut().commit().map_err(|e| e.to_string())) {
                Ok(()) => self.seg.committed_topics.clone_from(&self.seg.report.topics),
                Err(e) => self.mcap_write_failed(&e),
            }
        }
        self.commit_trajectories(false);
        self.write_report_or_warn();
        if self.segment_full() {
            self.rotate()?;
        }
        Ok(())
    }

    /// Whether the current segment is past its size or its age.
    fn segment_full(&self) -> bool {
        let size = self.seg.file.0.borrow().position();
        self.settings.segment_bytes().is_some_and(|max| size >= max)
            || self.settings.segment_duration().is_some_and(|max| self.seg.started.elapsed() >= max)
    }

    /// Finishes the current segment (as a clean stop does) and goes on in the next one.
    fn rotate(&mut self) -> Result<(), RecorderError> {
        self.seg.report.rotated = true;
        self.close_segment();
        let n = self.seg.report.segment + 1;
        let fin_ids: Vec<u32> = self.fins.iter().map(|f| f.id).collect();
        let cores: Vec<usize> = self.steal.iter().map(|s| s.core).collect();
        let (seg, ids) = open_segment(&self.dir, n, &self.settings, self.rt.clone(), &fin_ids, &cores)?;
        self.seg = seg;
        let several = self.fins.len() > 1;
        for (f, ids) in self.fins.iter_mut().zip(&ids.fins) {
            f.trajectory = open_trajectory(&self.dir, f.id, n, several)?;
            f.foreign_telemetry = 0;
            f.set_ids(ids);
            f.state.counts.clear();
            f.command.counts.clear();
            f.valve.counts.clear();
            f.telemetry.counts.clear();
            f.params.counts.clear();
            f.control.counts.clear();
            f.control_reply.counts.clear();
        }
        for ((stall, steal), &[stall_id, steal_id]) in self.stalls.iter_mut().zip(&mut self.steal).zip(&ids.cores) {
            stall.id = stall_id;
            stall.counts.clear();
            steal.id = steal_id;
            steal.counts = None;
        }
        self.sync_report();
        self.write_report_or_warn();
        Ok(())
    }

    fn mcap_failed(&self) -> bool {
        self.seg.file.0.borrow().failed().is_some()
    }

    /// The recording ends at its last commit: what was counted since then is unwritten.
    fn mcap_write_failed(&mut self, e: &str) {
        report_write_error(&self.seg.path, e);
        let seg = &mut self.seg;
        let total = |t: &BTreeMap<String, Vec<SourceCounts>>, topic: &str| -> u64 {
            t.get(topic).map_or(0, |v| v.iter().map(|c| c.recorded).sum())
        };
        for topic in seg.report.topics.keys() {
            let n = total(&seg.report.topics, topic) - total(&seg.committed_topics, topic);
            if n > 0 {
                *seg.report.unwritten.entry(topic.clone()).or_default() += n;
            }
        }
        seg.report.topics.clone_from(&seg.committed_topics);
        seg.report.write_errors.push(format!("{}: {e}", seg.report.recording));
    }

    fn commit_trajectories(&mut self, last: bool) {
        for f in &mut self.fins {
            let t = &mut f.trajectory;
            if t.file.failed().is_some() {
                continue;
            }
            let r = if last { t.file.commit_final() } else { t.file.commit() };
            match r {
                Ok(()) => t.committed_rows = t.rows,
                Err(e) => {
                    report_write_error(&t.path, &e.to_string());
                    t.unwritten_rows += t.rows - t.committed_rows;
                    t.rows = t.committed_rows;
                    self.seg.report.write_errors.push(format!("{}: {e}", t.name));
                }
            }
        }
        self.sync_report();
    }

    fn write_report_or_warn(&mut self) {
        if let Err(e) = self.write_report() {
            if !self.report_failed {
                eprintln!("fin-logger: {e}{}", filesystem_note(&self.seg.report_path));
            }
            self.report_failed = true;
        }
    }

    /// Writes the report to a temporary file and renames it over `logger.json` (atomic). When
    /// that fails (a full disk has no block for the new file), it overwrites the existing
    /// `logger.json` in place instead: a report of a few KiB fits in the blocks the previous
    /// one holds.
    fn write_report(&self) -> Result<(), RecorderError> {
        let path = &self.seg.report_path;
        let tmp = path.with_extension("json.tmp");
        let text = serde_json::to_string_pretty(&self.seg.report).expect("report serialises") + "\n";
        match std::fs::write(&tmp, &text).and_then(|()| std::fs::rename(&tmp, path)) {
            Ok(()) => Ok(()),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                let in_place = File::options().write(true).open(path).and_then(|f| {
                    f.write_all_at(text.as_bytes(), 0)?;
                    f.set_len(text.len() as u64)
                });
                in_place.map_err(|e2| write_err(path, format!("{e}; in place: {e2}")))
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
        let segment = self.seg.report.segment;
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
            encoding::encode_into(&sample, self.settings.encoding, &mut self.buf);
            self.seg.mcap.write_to_known_channel(&header, &self.buf).map_err(|e| write_err(&self.seg.path, e))?;
            // counted like a topic, so that logger.json says what the file holds; one
            // "publisher" per core and logger segment: a restarted logger counts afresh
            let counts = ch.counts.get_or_insert_with(|| SourceCounts {
                source_id: sample.source_id,
                publisher: format!("proc-stat-cpu{}-segment{segment}", ch.core),
                first_seq: sample.seq,
                first_stamp_ns: stamp,
                ..SourceCounts::default()
            });
            counts.recorded += 1;
            counts.last_seq = sample.seq;
            counts.last_stamp_ns = stamp;
            ch.seq += 1;
            ch.last_ns = total;
        }
        Ok(())
    }

    /// Drains every topic of every fin once, and the sentinels' stalls; counts its own
    /// allocator calls ([`DrainCost`]).
    pub fn drain_all(&mut self) -> Result<(), RecorderError> {
        let before = rt_alloc::stats().unwrap_or_default();
        rt_alloc::enter_rt();
        let result = self.drain_all_counted();
        rt_alloc::leave_rt();
        let after = rt_alloc::stats().unwrap_or_default();
        let messages = result.as_ref().map_or(0, |n| *n);
        self.drain.drains += 1;
        self.drain.messages += messages;
        self.drain.system_allocations += after.rt_system_allocations - before.rt_system_allocations;
        self.drain.pool_allocations += after.pool_allocations - before.pool_allocations;
        result.map(drop)
    }

    fn drain_all_counted(&mut self) -> Result<u64, RecorderError> {
        let mut out = Sink {
            mcap: &mut self.seg.mcap,
            mcap_path: &self.seg.path,
            report: &mut self.seg.report,
            log_time_ns: now_ns() + self.epoch_offset_ns,
            epoch_offset_ns: self.epoch_offset_ns,
            writing: self.seg.file.0.borrow().failed().is_none(),
            encoding: self.settings.encoding,
            buf: &mut self.buf,
            messages: 0,
            new_publisher_allocations: &mut self.drain.new_publisher_allocations,
        };
        for stall in &mut self.stalls {
            drain_channel(stall, &mut out, |_, _| {})?;
        }
        for f in &mut self.fins {
            drain_channel(&mut f.state, &mut out, |_, _| {})?;
            drain_channel(&mut f.command, &mut out, |_, _| {})?;
            drain_channel(&mut f.valve, &mut out, |_, _| {})?;
            drain_channel(&mut f.params, &mut out, |_, _| {})?;
            drain_channel(&mut f.control, &mut out, |_, _| {})?;
            drain_channel(&mut f.control_reply, &mut out, |_, _| {})?;
            let t = &mut f.trajectory;
            let writing_rows = t.file.failed().is_none();
            let foreign = &mut f.foreign_telemetry;
            drain_channel(&mut f.telemetry, &mut out, |own, s: &TelemetrySample| {
                if !own {
                    *foreign += 1;
                } else if writing_rows {
                    // in memory until the commit: cannot fail
                    let _ = finstack_data::trajectory::write_row(&mut t.file, &s.trajectory_row());
                    t.rows += 1;
                } else {
                    t.unwritten_rows += 1;
                }
            })?;
        }
        Ok(out.messages)
    }

    /// Closes the current segment's files (the MCAP with its full summary) and writes its
    /// final report.
    fn close_segment(&mut self) {
        self.sync_report();
        if !self.mcap_failed() {
            let finished = self.seg.mcap.finish().map_err(|e| e.to_string());
            match finished.and_then(|_| self.seg.file.0.borrow_mut().commit_final().map_err(|e| e.to_string())) {
                Ok(()) => self.seg.committed_topics.clone_from(&self.seg.report.topics),
                Err(e) => self.mcap_write_failed(&e),
            }
        }
        self.commit_trajectories(true);
        self.seg.report.finished = true;
        self.write_report_or_warn();
    }

    /// Closes the files (the MCAP with its full summary), writes the report; returns it. Only
    /// a report that cannot be written is an error.
    pub fn finish(mut self) -> Result<LoggerReport, RecorderError> {
        self.close_segment();
        self.write_report().inspect_err(|e| eprintln!("fin-logger: {e}{}", filesystem_note(&self.seg.report_path)))?;
        Ok(self.seg.report)
    }
}

impl FinRecording {
    fn set_ids(&mut self, ids: &[u16; 7]) {
        [
            self.state.id,
            self.command.id,
            self.valve.id,
            self.telemetry.id,
            self.params.id,
            self.control.id,
            self.control_reply.id,
        ] = *ids;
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
