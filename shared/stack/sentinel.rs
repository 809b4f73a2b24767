//! `fin-sentinel`: the witness of the deadline proof. One small process per core the stack
//! uses, SCHED_FIFO above every stack process (`[sentinel] priority`, 99 by default), pinned,
//! mlocked, waking on an absolute-time `clock_nanosleep` loop at `[sentinel] rate_hz`.
//!
//! A wake-up later than `[sentinel] threshold_us` means that nothing of lower priority — no
//! process of the stack — could run on that core either, for at least that long: the core
//! was taken from everyone (the host descheduled the vCPU, an interrupt storm, a hog above the
//! stack). Each such stall is kept as `(core, release_ns, late_ns)` in a list allocated before
//! the loop, and published on `host/<core>/stall` ([`StallSample`]), which the logger records.
//! At exit the sentinel writes `sentinel-<core>.json` (every stall) and
//! `sentinel-<core>.hgrm`/`.hist` (its wake-up lateness). [`finstack_ops::merge`] then lays the
//! stack's misses beside the stalls of their cores, one by one.
//!
//! It is its own process, not a thread of a stack process, so that a stalled stack process
//! cannot stall it, and a stalled sentinel says the core, not a process, was stalled.

use serde::{Deserialize, Serialize};

use finstack_config::Config;
use finstack_rt::latency::{LatencyFigures, LatencyHistogram};
use finstack_rt::{now_ns, termination_requested, PeriodicClock, RtReport, RtRequest};
use finstack_wire::ipc::{Ipc, TopicPublisher};
use finstack_wire::samples::StallSample;

/// Stalls kept per run; later ones are counted in [`SentinelReport::stalls_dropped`] (and
/// still published).
pub const STALL_CAPACITY: usize = 1 << 16;

/// The node name of the sentinel of `core`.
pub fn node_name(core: usize) -> String {
    format!("fin-sentinel-{core}")
}

/// The report file of the sentinel of `core`: `sentinel-<core>.json`.
pub fn report_file(core: usize) -> String {
    format!("sentinel-{core}.json")
}

/// The real-time request of the sentinel of `core`.
pub fn rt_request(cfg: &Config, core: usize) -> RtRequest {
    RtRequest {
        core: Some(core),
        fifo_priority: Some(cfg.sentinel.priority),
        lock_memory: true,
        prefault_stack_bytes: 256 * 1024,
        cpu_dma_latency_zero: true,
        require: cfg.rt.require_rt,
    }
}

/// The sentinel's first release, in the period after the one `now_ns` falls in. With `offset` (the default, `[sentinel]
/// offset`) its releases fall half a period off every multiple of its period, t = (n + ½)·period
/// on CLOCK_MONOTONIC. The controller's releases fall on multiples of the loop period
/// (`fin-controller` aligns its t₀), so when the loop period is a multiple of the sentinel's
/// (4 kHz against 100 Hz or 1 kHz) the two are never due together: one timer interrupt never
/// wakes both, and the sentinel (above the controller) never runs in front of it at a release.
/// Without, they fall on the multiples, with the controller's (`finstack bench --compare
/// sentinel-offset` measures the difference).
///
/// ```
/// use finstack_stack::sentinel::first_release_ns;
/// assert_eq!(first_release_ns(1_000_100, 250_000, true), 1_375_000);
/// assert_eq!(first_release_ns(1_000_100, 250_000, false), 1_250_000);
/// ```
pub fn first_release_ns(now_ns: u64, period_ns: u64, offset: bool) -> u64 {
    (now_ns / period_ns + 1) * period_ns + if offset { period_ns / 2 } else { 0 }
}

/// What a sentinel leaves in the run directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SentinelReport {
    /// The core watched.
    pub core: usize,
    /// Wake-ups per second.
    pub rate_hz: f64,
    /// A wake-up later than this was a stall, ns.
    pub threshold_ns: u64,
    /// The scheduling obtained.
    pub rt: RtReport,
    /// First and last wake-up, CLOCK_MONOTONIC ns: the stalls cover this interval.
    pub first_wake_ns: u64,
    /// …
    pub last_wake_ns: u64,
    /// Wake-ups.
    pub wakes: u64,
    /// Releases skipped because a wake-up came after the next one (inside stalls).
    pub skipped_periods: u64,
    /// Every stall, by time (the first [`STALL_CAPACITY`]).
    pub stalls: Vec<StallSample>,
    /// Stalls beyond the capacity: not in `stalls`.
    pub stalls_dropped: u64,
    /// Stall samples published on `host/<core>/stall`.
    pub published: u64,
    /// Publishes that failed, or were not tried because the topic could not be opened.
    pub publish_errors: u64,
    /// Wake-up lateness, ns.
    pub wake_ns: LatencyFigures,
    /// Allocator activity inside the loop (`None` when `RtAllocator` is not installed).
    #[serde(default)]
    pub loop_allocations: Option<finstack_rt::alloc::RtAllocStats>,
    /// The peer-connect part of `loop_allocations`: connecting subscribers inside sends.
    #[serde(default)]
    pub peer_connect: finstack_rt::alloc::SystemCalls,
}

/// The sentinel's loop and what it has seen so far.
pub struct Sentinel {
    core: usize,
    period_ns: u64,
    /// Releases half a period off the multiples of the period ([`first_release_ns`]).
    offset: bool,
    threshold_ns: u64,
    rate_hz: f64,
    publisher: Option<TopicPublisher<StallSample>>,
    stalls: Vec<StallSample>,
    dropped: u64,
    published: u64,
    publish_errors: u64,
    wake: LatencyHistogram,
    wakes: u64,
    skipped: u64,
    first_wake_ns: u64,
    last_wake_ns: u64,
    peer_connect: finstack_rt::alloc::SystemCalls,
}

impl Sentinel {
    /// A sentinel for `core`, publishing on `host/<core>/stall` through `ipc` when the topic
    /// opens (a sentinel without it still records its stalls: it warns and goes on).
    pub fn new(cfg: &Config, ipc: &Ipc, core: usize) -> Self {
        let publisher = match ipc.publisher_at::<StallSample>(core as u32) {
            Ok(p) => Some(p),
            Err(e) => {
                eprintln!("fin-sentinel: WARNING: core {core}: {e}; stalls go to the report only");
                None
            }
        };
        Self {
            core,
            period_ns: cfg.sentinel.period_ns(),
            offset: cfg.sentinel.offset,
            threshold_ns: cfg.sentinel.threshold_ns(),
            rate_hz: cfg.sentinel.rate_hz,
            publisher,
            stalls: Vec::with_capacity(STALL_CAPACITY),
            dropped: 0,
            published: 0,
            publish_errors: 0,
            wake: LatencyHistogram::new(),
            wakes: 0,
            skipped: 0,
            first_wake_ns: 0,
            last_wake_ns: 0,
            peer_connect: finstack_rt::alloc::SystemCalls::default(),
        }
    }

    /// Wakes every period until SIGINT/SIGTERM. Nothing in the loop allocates: the stall list
    /// is allocated in [`Sentinel::new`], the histogram's counts before the first record.
    pub fn run(&mut self) {
        let mut clock = PeriodicClock::new(first_release_ns(now_ns(), self.period_ns, self.offset), self.period_ns);
        finstack_rt::alloc::enter_rt();
        loop {
            let r = clock.wait();
            if termination_requested() {
                break;
            }
            self.observe(r.release_ns, r.wake_ns);
            self.skipped += clock.finish(now_ns());
        }
        finstack_rt::alloc::leave_rt();
    }

    /// Takes one wake-up: `wake_ns` for the release due at `release_ns`.
    pub fn observe(&mut self, release_ns: u64, wake_ns: u64) {
        let late = wake_ns.saturating_sub(release_ns);
        self.wake.record(late);
        if self.wakes == 0 {
            self.first_wake_ns = wake_ns;
        }
        self.wakes += 1;
        let prev_wake_ns = std::mem::replace(&mut self.last_wake_ns, wake_ns);
        if late <= self.threshold_ns {
            return;
        }
        let seq = self.stalls.len() as u64 + self.dropped;
        let (core, source_id) = (self.core as u32, self.core as u32);
        let stall = StallSample { seq, release_ns, late_ns: late, prev_wake_ns, core, source_id };
        if self.stalls.len() < self.stalls.capacity() {
            self.stalls.push(stall);
        } else {
            self.dropped += 1;
        }
        // iceoryx2 0.10 connects a subscriber that joined since the last send inside it: the
        // peer-connect cost, counted apart.
        let (sent, cost) = finstack_rt::alloc::count_system_calls(|| self.publisher.as_ref().map(|p| p.send(stall)));
        self.peer_connect.add(cost);
        match sent {
            Some(Ok(_)) => self.published += 1,
            Some(Err(_)) | None => self.publish_errors += 1,
        }
    }

    /// The wake-up lateness histogram.
    pub fn wake(&self) -> &LatencyHistogram {
        &self.wake
    }

    /// The report, with the scheduling obtained `rt`.
    pub fn report(&self, rt: RtReport) -> SentinelReport {
        SentinelReport {
            core: self.core,
            rate_hz: self.rate_hz,
            threshold_ns: self.threshold_ns,
            rt,
            first_wake_ns: self.first_wake_ns,
            last_wake_ns: self.last_wake_ns,
            wakes: self.wakes,
            skipped_periods: self.skipped,
            stalls: self.stalls.clone(),
            stalls_dropped: self.dropped,
            published: self.published,
            publish_errors: self.publish_errors,
            wake_ns: self.wake.figures(),
            loop_allocations: finstack_rt::alloc::stats(),
            peer_connect: self.peer_connect,
        }
    }
}
