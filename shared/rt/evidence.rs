//! What a thread can learn about its own cycle from the kernel: how long it ran, how long it
//! waited runnable for a CPU, and how often it gave up the CPU or had it taken. Read at the
//! wake-up and when the cycle's command is out, the differences say where the cycle's time
//! went ([`CycleEvidence`]), and so whose a miss was.
//!
//! - CPU time: `CLOCK_THREAD_CPUTIME_ID`. On a kernel with `CONFIG_PARAVIRT_TIME_ACCOUNTING`
//!   it excludes steal: time the host ran something else while the vCPU was ours does not
//!   count. Without `CONFIG_IRQ_TIME_ACCOUNTING` (as here) interrupt handlers that ran on top
//!   of the thread do count.
//! - Run delay: the second field of `/proc/thread-self/schedstat` (`sched_info.run_delay`),
//!   time spent runnable on a run queue, not running. The file is opened once, before the
//!   loop, and read with one `pread` into a buffer on the stack: no allocation.
//! - Context switches: `getrusage(RUSAGE_THREAD)`, voluntary (it slept: a blocking call) and
//!   involuntary (the scheduler took the CPU).
//!
//! Wall time in a cycle that is neither CPU time nor run delay, with no voluntary switch, is
//! time the thread was current but not running: stolen by the host.

use std::fs::File;
use std::os::unix::fs::FileExt;

use serde::{Deserialize, Serialize};

/// The thread's own clocks at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ThreadTimes {
    /// CLOCK_MONOTONIC, ns.
    pub wall_ns: u64,
    /// CLOCK_THREAD_CPUTIME_ID, ns.
    pub cpu_ns: u64,
    /// Time spent runnable and waiting for a CPU since the thread began, ns.
    pub run_delay_ns: u64,
    /// Voluntary context switches since the thread began.
    pub voluntary: u64,
    /// Involuntary context switches since the thread began.
    pub involuntary: u64,
}

/// Reads the calling thread's [`ThreadTimes`]. Create it on the thread it measures: the
/// schedstat file is `/proc/thread-self`'s of the creating thread.
#[derive(Debug)]
pub struct ThreadClock {
    schedstat: Option<File>,
}

impl ThreadClock {
    /// Opens the calling thread's schedstat (run delay is 0 where it cannot be read: a
    /// kernel without `CONFIG_SCHED_INFO`).
    pub fn for_current_thread() -> Self {
        Self { schedstat: File::open("/proc/thread-self/schedstat").ok() }
    }

    /// Whether the run delay is read (the schedstat file opened).
    pub fn has_run_delay(&self) -> bool {
        self.schedstat.is_some()
    }

    /// The thread's clocks now: three system calls, no allocation.
    pub fn read(&self) -> ThreadTimes {
        let wall_ns = crate::now_ns();
        let cpu_ns = self.cpu_ns();
        let run_delay_ns = self.run_delay_ns();
        let (voluntary, involuntary) = self.switches();
        ThreadTimes { wall_ns, cpu_ns, run_delay_ns, voluntary, involuntary }
    }

    /// The thread's CPU time, ns (`CLOCK_THREAD_CPUTIME_ID`: one system call, or a vDSO read
    /// where the kernel offers it).
    pub fn cpu_ns(&self) -> u64 {
        let cpu = rustix::time::clock_gettime(rustix::time::ClockId::ThreadCPUTime);
        cpu.tv_sec as u64 * 1_000_000_000 + cpu.tv_nsec as u64
    }

    /// The thread's run delay so far, ns (one `pread` of its schedstat; 0 without it).
    pub fn run_delay_ns(&self) -> u64 {
        self.schedstat.as_ref().map_or(0, |f| {
            let mut buf = [0u8; 96];
            let n = f.read_at(&mut buf, 0).unwrap_or(0);
            parse_run_delay(&buf[..n]).unwrap_or(0)
        })
    }

    /// The thread's voluntary and involuntary context switches so far (`getrusage`).
    pub fn switches(&self) -> (u64, u64) {
        // Stays libc: rustix does not wrap getrusage.
        // SAFETY: getrusage fills the zeroed struct it is given.
        let usage = unsafe {
            let mut u: libc::rusage = std::mem::zeroed();
            libc::getrusage(libc::RUSAGE_THREAD, &mut u);
            u
        };
        (usage.ru_nvcsw as u64, usage.ru_nivcsw as u64)
    }
}

/// The second number of a schedstat line `"<cpu ns> <run delay ns> <slices>\n"`.
fn parse_run_delay(line: &[u8]) -> Option<u64> {
    let mut fields = line.split(|b| b.is_ascii_whitespace()).filter(|f| !f.is_empty());
    let field = fields.nth(1)?;
    let mut v: u64 = 0;
    for &b in field {
        if !b.is_ascii_digit() {
            return None;
        }
        v = v.checked_mul(10)?.checked_add(u64::from(b - b'0'))?;
    }
    Some(v)
}

/// Where one cycle's time went, from the thread's own clocks: the wake-up (release → wake)
/// and the cycle (wake → command published). Stored in each telemetry sample and with each
/// miss.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CycleEvidence {
    /// Whether the thread's clocks were read (false: no evidence, as from an older report).
    pub measured: bool,
    /// Release → wake, ns.
    pub wake_late_ns: u64,
    /// Of that, runnable but not running (woken, and waiting for the CPU), ns.
    pub wake_run_delay_ns: u64,
    /// Wake → publish, ns.
    pub cycle_ns: u64,
    /// CPU time the thread got in the cycle, ns.
    pub cpu_ns: u64,
    /// Runnable but not running in the cycle, ns.
    pub run_delay_ns: u64,
    /// Voluntary switches in the cycle: it slept.
    pub voluntary_switches: u64,
    /// Involuntary switches in the cycle: the CPU was taken.
    pub involuntary_switches: u64,
    /// Wall time spent waiting for the lockstep plant's state in the cycle, ns.
    pub lockstep_wait_ns: u64,
    /// For a thread woken by another's event rather than its own timer (the valve driver,
    /// woken by the controller's notify): when the event's cause happened (the command's
    /// write), CLOCK_MONOTONIC ns. `wake_late_ns` then counts from it, not from the release.
    /// 0 for a timer release.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub woken_by_ns: u64,
    /// Whether the clocks were read at the previous cycle's publish too, so that the
    /// `since_publish_*` figures below are measured.
    #[serde(default)]
    pub since_publish_measured: bool,
    /// From the previous cycle's publish to this wake-up (the previous cycle's end, the way
    /// into the sleep, the sleep, the wake-up), wall time, ns…
    #[serde(default)]
    pub since_publish_ns: u64,
    /// … the CPU time the thread got in it, ns …
    #[serde(default)]
    pub since_publish_cpu_ns: u64,
    /// … and its voluntary switches: 0 means it never slept, so the release came while the
    /// thread was still current.
    #[serde(default)]
    pub since_publish_voluntary: u64,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

impl CycleEvidence {
    /// The evidence of a cycle released at `release_ns`, from the clocks read at the end of
    /// the previous cycle (`before`: `None` for the first), at the wake-up and at the
    /// publish.
    pub fn between(release_ns: u64, before: Option<&ThreadTimes>, wake: &ThreadTimes, publish: &ThreadTimes) -> Self {
        Self {
            measured: true,
            wake_late_ns: wake.wall_ns.saturating_sub(release_ns),
            wake_run_delay_ns: before.map_or(0, |b| wake.run_delay_ns.saturating_sub(b.run_delay_ns)),
            cycle_ns: publish.wall_ns.saturating_sub(wake.wall_ns),
            cpu_ns: publish.cpu_ns.saturating_sub(wake.cpu_ns),
            run_delay_ns: publish.run_delay_ns.saturating_sub(wake.run_delay_ns),
            voluntary_switches: publish.voluntary.saturating_sub(wake.voluntary),
            involuntary_switches: publish.involuntary.saturating_sub(wake.involuntary),
            lockstep_wait_ns: 0,
            woken_by_ns: 0,
            since_publish_measured: before.is_some(),
            since_publish_ns: before.map_or(0, |b| wake.wall_ns.saturating_sub(b.wall_ns)),
            since_publish_cpu_ns: before.map_or(0, |b| wake.cpu_ns.saturating_sub(b.cpu_ns)),
            since_publish_voluntary: before.map_or(0, |b| wake.voluntary.saturating_sub(b.voluntary)),
        }
    }

    /// The evidence of a wake-up of a thread that blocked on an event (`before`: its clocks
    /// just before it blocked) and was woken by a cause at `woken_by_ns` (the command's
    /// write), handled until `done`. The run delay since `before` counts as the wake-up's
    /// only as far as the cause: a thread woken by an earlier event of the same wake-up (the
    /// newest command supersedes older ones) waited runnable before it, for the older one.
    pub fn woken(woken_by_ns: u64, before: &ThreadTimes, wake: &ThreadTimes, done: &ThreadTimes) -> Self {
        let mut e = Self::between(woken_by_ns, Some(before), wake, done);
        e.wake_run_delay_ns = e.wake_run_delay_ns.min(e.wake_late_ns);
        e.woken_by_ns = woken_by_ns;
        e
    }

    /// Whether nothing was measured (serde's `skip_serializing_if`).
    pub fn is_unmeasured(&self) -> bool {
        !self.measured
    }

    /// Time in the cycle the thread was neither running nor runnable, ns: asleep (with a
    /// voluntary switch) or, without one, stolen.
    pub fn off_cpu_ns(&self) -> u64 {
        self.cycle_ns.saturating_sub(self.cpu_ns).saturating_sub(self.run_delay_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_delay_is_the_second_field() {
        assert_eq!(parse_run_delay(b"530214 1234 2\n"), Some(1234));
        assert_eq!(parse_run_delay(b"530214\n"), None);
        assert_eq!(parse_run_delay(b"1 x2 3"), None);
    }

    #[test]
    fn a_busy_thread_runs_and_a_sleeping_one_switches() {
        let clock = ThreadClock::for_current_thread();
        let a = clock.read();
        let t = crate::now_ns() + 20_000_000;
        while crate::now_ns() < t {
            std::hint::spin_loop();
        }
        let b = clock.read();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let c = clock.read();
        let busy = CycleEvidence::between(a.wall_ns, None, &a, &b);
        let asleep = CycleEvidence::between(b.wall_ns, None, &b, &c);
        // the spin ran on the CPU (bounds wide: the host may take the vCPU meanwhile)
        assert!(busy.cpu_ns > 1_000_000, "{busy:?}");
        assert!(busy.cpu_ns <= busy.cycle_ns + 1_000_000, "{busy:?}");
        // the sleep gave up the CPU, and its time was off the CPU
        assert!(asleep.voluntary_switches >= 1, "{asleep:?}");
        assert!(asleep.cpu_ns < asleep.cycle_ns / 2, "{asleep:?}");
        assert!(asleep.off_cpu_ns() >= 10_000_000, "{asleep:?}");
        if clock.has_run_delay() {
            assert!(c.run_delay_ns >= a.run_delay_ns);
        }
    }
}
