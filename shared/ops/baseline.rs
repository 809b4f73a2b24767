//! The platform baseline: a bare absolute-time timer loop with the controller's policy and
//! core (cyclictest's method — `clock_nanosleep(TIMER_ABSTIME)` on CLOCK_MONOTONIC, SCHED_FIFO,
//! `mlockall`, one latency sample per wake-up, missed periods skipped and counted). Whatever
//! latency it shows is the machine's own floor; the stack cannot do better.

use std::sync::mpsc::SyncSender;

use finstack_rt::latency::{LatencyHistogram, Outlier, OutlierLog};
use finstack_rt::{self as rt, now_ns, termination_requested, PeriodicClock, RtReport, RtRequest, RtSetupError};
use finstack_stack::tracer::LateWake;

/// What one baseline phase measured.
#[derive(Debug, Clone)]
pub struct BaselineResult {
    /// Wake latency = actual wake − release, ns.
    pub wake: LatencyHistogram,
    /// Releases skipped because a wake-up came after the next release.
    pub skipped_periods: u64,
    /// The late wake-ups by cycle number.
    pub miss_events: Vec<Outlier>,
    /// Scheduling obtained by the measuring thread.
    pub rt: RtReport,
    /// Every wake-up as (release time, lateness), ns, in loop order: for the interval log
    /// written after the loop (the buffer is allocated before it, `cycles` entries).
    pub samples: Vec<(u64, u64)>,
}

/// The baseline loop's thread name, as a kernel trace shows it.
pub const THREAD_NAME: &str = "fin-baseline";

/// Runs `cycles` releases of a bare timer loop with period `period_ns` on a new thread
/// ([`THREAD_NAME`]) set up by `request` (core, SCHED_FIFO priority, mlockall). Each wake-up
/// later than `deadline_ns` goes to `late` too, when given (a kernel tracer's feed: a
/// `try_send`, which neither blocks nor allocates). Stops early on SIGINT/SIGTERM.
pub fn run_timer_baseline(
    request: &RtRequest,
    period_ns: u64,
    deadline_ns: u64,
    cycles: u64,
    late: Option<SyncSender<LateWake>>,
) -> Result<BaselineResult, RtSetupError> {
    let request = request.clone();
    std::thread::scope(|scope| {
        std::thread::Builder::new()
            .name(THREAD_NAME.to_string())
            .spawn_scoped(scope, move || {
                let (rt_report, _guard) = rt::setup(&request)?;
                let mut wake = LatencyHistogram::new();
                let mut events = OutlierLog::with_capacity(4096);
                let mut samples = Vec::with_capacity(usize::try_from(cycles).unwrap_or(usize::MAX));
                let mut clock = PeriodicClock::new(now_ns() + period_ns, period_ns);
                // Releases 0..cycles: a skipped release is counted, not replaced by a later one,
                // so measured + skipped = cycles, as in the controller's loop.
                while clock.next_index() < cycles {
                    let r = clock.wait();
                    let k = r.index;
                    if termination_requested() {
                        break;
                    }
                    let late_ns = r.wake_ns - r.release_ns;
                    wake.record(late_ns);
                    if samples.len() < samples.capacity() {
                        samples.push((r.release_ns, late_ns));
                    }
                    if late_ns > deadline_ns {
                        events.push(Outlier::new(k, r.release_ns, late_ns));
                        if let Some(tx) = &late {
                            let _ = tx.try_send((k, r.release_ns, r.wake_ns));
                        }
                    }
                    clock.finish(now_ns());
                }
                Ok(BaselineResult {
                    wake,
                    // not the releases an overrun at the end skipped past the last one
                    skipped_periods: clock.skipped_total() - clock.next_index().saturating_sub(cycles),
                    miss_events: events.events().to_vec(),
                    rt: rt_report,
                    samples,
                })
            })
            .expect("the baseline thread starts")
            .join()
            .expect("baseline thread does not panic")
    })
}
