//! `fin-tracer`: the kernel's own record of each miss (`finstack run --trace`,
//! `[trace] enabled`). A SCHED_OTHER process on the I/O core that streams, from a tracefs
//! instance of its own, the stack's cores' `sched_switch`, `sched_wakeup`,
//! `sched_stat_runtime`, `irq_handler_entry/exit`, `softirq_entry/exit` and
//! `hrtimer_expire_entry` events on CLOCK_MONOTONIC (`trace_clock` = `mono`), and keeps the
//! last [`WINDOW_NS`] of them in memory.
//!
//! It learns of each miss from the controller's telemetry (`DEADLINE_MISS`, from the fin's
//! controller only), and once the trace has passed the miss's end it writes
//! `misses/k<k>.txt`: the verdict, then the controller core's timeline over
//! `[release − one period, release + response]`. At exit it writes `tracer.json` with every
//! verdict; [`finstack_data::attribution::apply_verdict`] lets each feed its miss's cause.
//!
//! Without root or tracefs it says why in `tracer.json` (`available: false`) and the stack
//! runs on without it.

pub mod timeline;

use std::collections::VecDeque;
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::origin::{Origins, Sender};
use finstack_config::Config;
use finstack_data::attribution::TraceVerdict;
use finstack_rt::termination_requested;
use finstack_wire::ipc::{Ipc, IpcError, TopicSubscriber};
use finstack_wire::samples::{command_flags, TelemetrySample};
use timeline::TraceLine;

/// How much trace the tracer keeps in memory, ns.
pub const WINDOW_NS: u64 = 3_000_000_000;
/// The report file.
pub const REPORT_FILE: &str = "tracer.json";
/// The folder of the miss files.
pub const MISSES_DIR: &str = "misses";
/// The events traced, `<system>/<event>`.
pub const EVENTS: [&str; 8] = [
    "sched/sched_switch",
    "sched/sched_wakeup",
    "sched/sched_stat_runtime",
    "irq/irq_handler_entry",
    "irq/irq_handler_exit",
    "irq/softirq_entry",
    "irq/softirq_exit",
    "timer/hrtimer_expire_entry",
];
/// The controller's thread name in the trace.
const CONTROLLER: &str = "fin-controller";
/// How long a miss waits for the trace to pass its end before it is written with what there is.
const MISS_WAIT: Duration = Duration::from_millis(500);
/// One read of the trace pipe, bytes: the page the kernel formats per read.
const READ_BYTES: usize = 4096;
/// Per-CPU ring buffer, KiB.
const BUFFER_KB: u32 = 8192;

/// What `fin-tracer` leaves in the run directory.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TracerReport {
    /// Whether the kernel trace ran.
    pub available: bool,
    /// Why not, when it did not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unavailable_because: Option<String>,
    /// The tracefs instance used.
    pub instance: String,
    /// The cores traced.
    pub cores: Vec<usize>,
    /// The events traced.
    pub events: Vec<String>,
    /// Lines read from the trace.
    pub lines_read: u64,
    /// Events the kernel's ring buffer overwrote before they were read (per-CPU `overrun`).
    pub lines_lost: u64,
    /// Misses seen in the telemetry.
    pub misses_seen: u64,
    /// Miss files written.
    pub misses_written: u64,
    /// One verdict per miss written.
    pub verdicts: Vec<TraceVerdict>,
}

impl TracerReport {
    /// Reads `tracer.json` in `dir`, if the run had a tracer.
    pub fn read(dir: &Path) -> Option<Self> {
        std::fs::read_to_string(dir.join(REPORT_FILE)).ok().and_then(|t| serde_json::from_str(&t).ok())
    }
}

/// Why the kernel trace could not run.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    /// tracefs is not mounted and could not be.
    #[error("tracefs is not available at {path} ({why}); `mount -t tracefs nodev {path}` as root")]
    NoTracefs {
        /// Where it was looked for.
        path: String,
        /// The mount error.
        why: String,
    },
    /// A tracefs file could not be written (not root, or the event is missing).
    #[error("{path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The stack's topics could not be opened.
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

/// A tracefs instance of the tracer's own, removed when dropped.
struct Instance {
    dir: PathBuf,
}

const TRACEFS: &str = "/sys/kernel/tracing";

impl Instance {
    fn create(cores: &[usize]) -> Result<Self, TraceError> {
        if !Path::new(TRACEFS).join("instances").is_dir() {
            mount_tracefs()?;
        }
        let dir = Path::new(TRACEFS).join("instances").join(format!("finstack-{}", std::process::id()));
        std::fs::create_dir_all(&dir)
            .map_err(|source| TraceError::Write { path: dir.display().to_string(), source })?;
        let me = Self { dir };
        let mask: u64 = cores.iter().map(|&c| 1u64 << c).sum();
        me.write("trace_clock", "mono")?;
        me.write("buffer_size_kb", &BUFFER_KB.to_string())?;
        me.write("tracing_cpumask", &format!("{mask:x}"))?;
        for e in EVENTS {
            me.write(&format!("events/{e}/enable"), "1")?;
        }
        me.write("tracing_on", "1")?;
        Ok(me)
    }

    fn write(&self, file: &str, value: &str) -> Result<(), TraceError> {
        let path = self.dir.join(file);
        std::fs::write(&path, value).map_err(|source| TraceError::Write { path: path.display().to_string(), source })
    }

    /// Events the ring buffer overwrote unread, over the traced CPUs.
    fn overruns(&self, cores: &[usize]) -> u64 {
        cores
            .iter()
            .filter_map(|c| std::fs::read_to_string(self.dir.join(format!("per_cpu/cpu{c}/stats"))).ok())
            .flat_map(|t| {
                t.lines().filter_map(|l| l.strip_prefix("overrun: ")?.trim().parse::<u64>().ok()).collect::<Vec<_>>()
            })
            .sum()
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        let _ = std::fs::write(self.dir.join("tracing_on"), "0");
        let _ = std::fs::remove_dir(&self.dir);
    }
}

fn mount_tracefs() -> Result<(), TraceError> {
    let target = std::ffi::CString::new(TRACEFS).expect("no NUL");
    let fstype = std::ffi::CString::new("tracefs").expect("no NUL");
    let source = std::ffi::CString::new("nodev").expect("no NUL");
    // Stays libc: rustix's mount feature is not built.
    // SAFETY: valid NUL-terminated strings; no data argument.
    let rc = unsafe { libc::mount(source.as_ptr(), target.as_ptr(), fstype.as_ptr(), 0, std::ptr::null()) };
    if rc == 0 {
        Ok(())
    } else {
        Err(TraceError::NoTracefs { path: TRACEFS.into(), why: std::io::Error::last_os_error().to_string() })
    }
}

/// A miss waiting for the trace to pass its end.
struct PendingMiss {
    k: u64,
    release_ns: u64,
    end_ns: u64,
    seen: Instant,
}

/// A late wake-up of a thread that is not the stack's controller (the bench's bare timer
/// loop), for [`Tracer::for_thread`]: cycle index, release and the end of its window
/// (the wake-up), CLOCK_MONOTONIC ns.
pub type LateWake = (u64, u64, u64);

/// Where the tracer learns of the misses it explains.
enum MissFeed {
    /// The controllers' telemetry (`DEADLINE_MISS`), from each fin's controller only.
    Telemetry(Vec<(TopicSubscriber<TelemetrySample>, Origins)>),
    /// A thread of the tracer's own process, through a channel.
    Channel(Receiver<LateWake>),
}

/// The tracer: the instance, its pipe, the rolling window and the misses.
pub struct Tracer {
    instance: Instance,
    pipe: File,
    partial: Vec<u8>,
    window: VecDeque<TraceLine>,
    feed: MissFeed,
    /// The late thread's name in the trace.
    thread: String,
    pending: Vec<PendingMiss>,
    last_k: Option<u64>,
    core: u32,
    period_ns: u64,
    out: PathBuf,
    report: TracerReport,
}

impl Tracer {
    /// Starts tracing the stack's cores of `cfg` and subscribes to every fin's telemetry.
    pub fn start(cfg: &Config, ipc: &Ipc, out: &Path) -> Result<Self, TraceError> {
        let telemetry = cfg
            .fin_ids()
            .into_iter()
            .map(|id| {
                let sub = ipc.quiet_subscriber_at::<TelemetrySample>(id, finstack_wire::ipc::MAX_SUBSCRIBER_BUFFER)?;
                let mut origins = Origins::new(id, Sender::of::<TelemetrySample>(&cfg.controller));
                origins.prime(&sub);
                Ok((sub, origins))
            })
            .collect::<Result<Vec<_>, IpcError>>()?;
        Self::open(cfg, out, MissFeed::Telemetry(telemetry), CONTROLLER)
    }

    /// Starts tracing the stack's cores of `cfg` for `thread` (its name in the trace), a
    /// thread on the controller's core that sends its late wake-ups through `late` (the
    /// bench's bare timer loop: `finstack bench` is then a cyclictest whose every spike has
    /// its window and verdict). Its miss files go to `out/misses/`.
    pub fn for_thread(cfg: &Config, out: &Path, thread: &str, late: Receiver<LateWake>) -> Result<Self, TraceError> {
        Self::open(cfg, out, MissFeed::Channel(late), thread)
    }

    fn open(cfg: &Config, out: &Path, feed: MissFeed, thread: &str) -> Result<Self, TraceError> {
        let cores = cfg.rt.stack_cores();
        let instance = Instance::create(&cores)?;
        let pipe_path = instance.dir.join("trace_pipe");
        let pipe = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(&pipe_path)
            .map_err(|source| TraceError::Write { path: pipe_path.display().to_string(), source })?;
        let report = TracerReport {
            available: true,
            instance: instance.dir.display().to_string(),
            cores: cores.clone(),
            events: EVENTS.iter().map(ToString::to_string).collect(),
            ..TracerReport::default()
        };
        let _ = std::fs::create_dir_all(out.join(MISSES_DIR));
        Ok(Self {
            instance,
            pipe,
            partial: Vec::new(),
            window: VecDeque::new(),
            feed,
            thread: thread.to_string(),
            pending: Vec::new(),
            last_k: None,
            core: cfg.rt.controller_core as u32,
            period_ns: cfg.loop_.period_ns(),
            out: out.to_path_buf(),
            report,
        })
    }

    /// Reads the trace and the telemetry until SIGINT/SIGTERM, every 10 ms; then writes the
    /// misses still pending.
    pub fn run(&mut self) {
        self.run_while(|| !termination_requested());
    }

    /// [`Tracer::run`] while `go` says so (a thread of another process's own: its stop flag).
    pub fn run_while(&mut self, go: impl Fn() -> bool) {
        while go() {
            let read = self.read_trace();
            self.take_misses();
            self.write_due(false);
            if read == 0 {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        self.read_trace();
        self.take_misses();
        self.write_due(true);
    }

    /// Reads what the pipe holds, a page at a time (the kernel formats at most a page of text
    /// per read of `trace_pipe`); returns the bytes read.
    fn read_trace(&mut self) -> usize {
        let mut buf = [0u8; READ_BYTES];
        let mut total = 0;
        loop {
            match self.pipe.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    total += n;
                    self.partial.extend_from_slice(&buf[..n]);
                }
                Err(_) => break, // EAGAIN: empty for now
            }
            if total > 16 * 1024 * 1024 {
                break;
            }
        }
        let mut start = 0;
        while let Some(i) = self.partial[start..].iter().position(|&b| b == b'\n') {
            let line = String::from_utf8_lossy(&self.partial[start..start + i]).into_owned();
            start += i + 1;
            if let Some(l) = TraceLine::parse(&line) {
                self.report.lines_read += 1;
                self.window.push_back(l);
            }
        }
        self.partial.drain(..start);
        let newest = self.window.back().map_or(0, |l| l.ts_ns);
        while self.window.front().is_some_and(|l| l.ts_ns + WINDOW_NS < newest) {
            self.window.pop_front();
        }
        total
    }

    /// Takes the misses the controller's telemetry flags (one per cycle, whichever fin).
    fn take_misses(&mut self) {
        let mut found = Vec::new();
        match &mut self.feed {
            MissFeed::Telemetry(subs) => {
                for (sub, origins) in subs {
                    let _ = sub.drain_with_origin(|publisher, t| {
                        if origins.admits(publisher, sub) && t.flags & command_flags::DEADLINE_MISS != 0 {
                            found.push((t.k, t.release_ns, t.publish_ns));
                        }
                    });
                }
            }
            MissFeed::Channel(late) => found.extend(late.try_iter()),
        }
        for (k, release_ns, end_ns) in found {
            if self.last_k == Some(k) || self.pending.iter().any(|p| p.k == k) {
                continue;
            }
            self.report.misses_seen += 1;
            self.last_k = Some(k);
            self.pending.push(PendingMiss { k, release_ns, end_ns, seen: Instant::now() });
        }
    }

    /// Writes the misses the trace has passed (all of them with `all`).
    fn write_due(&mut self, all: bool) {
        let newest = self.window.back().map_or(0, |l| l.ts_ns);
        let (due, waiting): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pending)
            .into_iter()
            .partition(|p| all || newest > p.end_ns + 1_000_000 || p.seen.elapsed() > MISS_WAIT);
        self.pending = waiting;
        for p in due {
            let from = p.release_ns.saturating_sub(self.period_ns);
            let lines: Vec<&TraceLine> =
                self.window.iter().filter(|l| l.cpu == self.core && l.ts_ns <= p.end_ns).collect();
            let analysis = timeline::analyse(&lines, from, p.end_ns, p.release_ns, &self.thread);
            let verdict = analysis.verdict(p.k, self.core, &self.thread);
            let path = self.out.join(MISSES_DIR).join(format!("k{}.txt", p.k));
            let what = if self.thread == CONTROLLER { "response" } else { "wake-up" };
            let mut text = format!(
                "# miss k={} of {} on core {}: release {} ns, {what} {:.3} ms\n# window [release - {:.3} ms, release + {what}]\nverdict: {}\n",
                p.k,
                self.thread,
                self.core,
                p.release_ns,
                (p.end_ns - p.release_ns) as f64 / 1e6,
                self.period_ns as f64 / 1e6,
                verdict.verdict
            );
            for l in lines.iter().filter(|l| l.ts_ns >= from) {
                text.push_str(&l.text);
                text.push('\n');
            }
            if std::fs::write(&path, text).is_ok() {
                self.report.misses_written += 1;
            }
            self.report.verdicts.push(verdict);
        }
    }

    /// The report so far.
    pub fn report(&mut self) -> TracerReport {
        self.report.lines_lost = self.instance.overruns(&self.report.cores);
        self.report.clone()
    }
}

/// The report of a tracer that could not start.
pub fn unavailable(cfg: &Config, why: &TraceError) -> TracerReport {
    TracerReport {
        available: false,
        unavailable_because: Some(why.to_string()),
        cores: cfg.rt.stack_cores(),
        events: EVENTS.iter().map(ToString::to_string).collect(),
        ..TracerReport::default()
    }
}
