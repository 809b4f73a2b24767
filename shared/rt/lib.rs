//! Real-time plumbing for the loop processes: CLOCK_MONOTONIC time, absolute-time periodic
//! releases (cyclictest's method), and the process set-up — core pinning, SCHED_FIFO,
//! `mlockall`, a prefaulted stack and `/dev/cpu_dma_latency` held at 0.
//!
//! ```no_run
//! use finstack_rt::{now_ns, PeriodicClock};
//! let mut clock = PeriodicClock::new(now_ns() + 10_000_000, 10_000_000); // 10 ms period
//! for _ in 0..3 {
//!     let release = clock.wait(); // sleeps with clock_nanosleep(TIMER_ABSTIME) until t_k
//!     // ... the cycle ...
//!     clock.finish(now_ns()); // skips (and counts) releases that already passed
//!     # let _ = release;
//! }
//! ```

pub mod alloc;
pub mod evidence;
pub mod latency;
pub mod pin;
pub mod platform;

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

/// The machine-wide folder of finstack's run-time files — the fins' claims and the iceoryx2
/// domain markers: shared by every user (mode 1777, like `/tmp`), so that one user's stack
/// also excludes another's.
pub fn runtime_dir() -> std::path::PathBuf {
    std::env::temp_dir().join("finstack")
}

/// CLOCK_MONOTONIC now, in nanoseconds. Comparable across processes on one host.
pub fn now_ns() -> u64 {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_ns` (absolute, `TIMER_ABSTIME`). Returns early
/// only when a termination signal was received (see [`termination_requested`]); other
/// interruptions resume the same absolute sleep.
pub fn sleep_until_ns(t_ns: u64) {
    let ts = rustix::time::Timespec { tv_sec: (t_ns / 1_000_000_000) as _, tv_nsec: (t_ns % 1_000_000_000) as _ };
    loop {
        let rc = rustix::thread::clock_nanosleep_absolute(rustix::time::ClockId::Monotonic, &ts);
        if rc != Err(rustix::io::Errno::INTR) || termination_requested() {
            return;
        }
    }
}

/// One release of a [`PeriodicClock`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Release {
    /// Release index n: t_n = t_0 + n·period.
    pub index: u64,
    /// t_n, CLOCK_MONOTONIC ns.
    pub release_ns: u64,
    /// When the sleep actually returned, ns.
    pub wake_ns: u64,
    /// Releases skipped just before this one (the previous cycle overran them).
    pub skipped_before: u64,
}

/// Absolute-time periodic releases t_n = t_0 + n·period that never drift. A release that has
/// already passed when the previous cycle finishes is skipped and counted, never replayed:
/// the clock resynchronises to the next period boundary without a catch-up burst.
#[derive(Debug, Clone)]
pub struct PeriodicClock {
    t0_ns: u64,
    period_ns: u64,
    next: u64,
    skipped_pending: u64,
    skipped_total: u64,
}

impl PeriodicClock {
    /// Releases at `t0_ns + n·period_ns`, n = 0, 1, …
    pub fn new(t0_ns: u64, period_ns: u64) -> Self {
        Self { t0_ns, period_ns, next: 0, skipped_pending: 0, skipped_total: 0 }
    }

    /// Releases at `t0_ns + n·period_ns` from n = `next` on (a loop that resumes a run).
    pub fn starting_at(t0_ns: u64, period_ns: u64, next: u64) -> Self {
        Self { t0_ns, period_ns, next, skipped_pending: 0, skipped_total: 0 }
    }

    /// t_n in ns.
    pub fn release_ns(&self, n: u64) -> u64 {
        self.t0_ns + n * self.period_ns
    }

    /// The period in ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Sleeps until the next release and returns it.
    pub fn wait(&mut self) -> Release {
        let release_ns = self.release_ns(self.next);
        sleep_until_ns(release_ns);
        let wake_ns = now_ns();
        let r = Release { index: self.next, release_ns, wake_ns, skipped_before: self.skipped_pending };
        self.skipped_pending = 0;
        r
    }

    /// Ends the current cycle at `done_ns`: the next release is the first one still in the
    /// future; the ones in between are skipped. Returns how many were skipped.
    pub fn finish(&mut self, done_ns: u64) -> u64 {
        let mut n = self.next + 1;
        while self.release_ns(n) <= done_ns {
            n += 1;
        }
        let skipped = n - self.next - 1;
        self.next = n;
        self.skipped_pending += skipped;
        self.skipped_total += skipped;
        skipped
    }

    /// The index of the release [`PeriodicClock::wait`] sleeps until next.
    pub fn next_index(&self) -> u64 {
        self.next
    }

    /// Releases skipped since the start.
    pub fn skipped_total(&self) -> u64 {
        self.skipped_total
    }
}

static TERMINATION: AtomicBool = AtomicBool::new(false);

extern "C" fn on_termination(_sig: libc::c_int) {
    TERMINATION.store(true, Ordering::SeqCst);
}

/// Installs SIGINT/SIGTERM handlers that only set a flag (no `SA_RESTART`, so blocking calls
/// return and the loop can look at [`termination_requested`]).
pub fn install_termination_handler() {
    // Stays libc: rustix has no sigaction, nix's is unsafe as well, and signal-hook sets the
    // SA_RESTART that would keep blocking waits from returning.
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_termination as *const () as usize;
        libc::sigemptyset(&mut action.sa_mask);
        action.sa_flags = 0;
        libc::sigaction(libc::SIGINT, &action, std::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &action, std::ptr::null_mut());
    }
}

/// Whether SIGINT or SIGTERM arrived since [`install_termination_handler`].
pub fn termination_requested() -> bool {
    TERMINATION.load(Ordering::Relaxed)
}

static STALL_REQUEST_US: AtomicU64 = AtomicU64::new(0);

extern "C" fn on_stall_request(_sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    // SAFETY: the kernel hands a valid siginfo to an SA_SIGINFO handler; reading its value
    // and storing to an atomic are async-signal-safe.
    let us = unsafe { (*info).si_value().sival_ptr as usize as u64 };
    STALL_REQUEST_US.store(us, Ordering::SeqCst);
}

/// The signal of [`request_stall`].
pub const STALL_SIGNAL: libc::c_int = libc::SIGUSR1;

/// Fault rehearsal (`--fault stall:controller@…`): installs the handler through which
/// [`request_stall`] asks this process to burn CPU, or sleep, inside its next cycle
/// ([`take_stall_request`]). `SA_RESTART`, so it interrupts nothing.
pub fn install_stall_injection() {
    // SAFETY: the handler only reads its siginfo and stores to an atomic.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_stall_request as *const () as usize;
        libc::sigemptyset(&mut action.sa_mask);
        action.sa_flags = libc::SA_SIGINFO | libc::SA_RESTART;
        libc::sigaction(STALL_SIGNAL, &action, std::ptr::null_mut());
    }
}

/// Asks process `pid` (which called [`install_stall_injection`]) to stall `duration_ns`
/// inside its next cycle, burning CPU or (`sleep`) asleep: `sigqueue(2)` with the length in
/// µs as the signal's value, its top bit set for a sleep.
pub fn request_stall(pid: u32, duration_ns: u64, sleep: bool) -> std::io::Result<()> {
    let us = (duration_ns / 1000) | if sleep { STALL_SLEEP_BIT } else { 0 };
    let value = libc::sigval { sival_ptr: us as usize as *mut libc::c_void };
    // SAFETY: sigqueue takes a pid, a signal number and a plain value.
    if unsafe { libc::sigqueue(pid as libc::pid_t, STALL_SIGNAL, value) } == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// The flag of a sleeping stall in [`request_stall`]'s value.
const STALL_SLEEP_BIT: u64 = 1 << 63;

/// A stall asked for by [`request_stall`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StallRequest {
    /// How long, ns (0: none asked for).
    pub ns: u64,
    /// Asleep (a blocking call inside the cycle) rather than burning CPU.
    pub sleep: bool,
}

impl StallRequest {
    /// Stalls as asked: burns the CPU, or sleeps, that long; nothing when none was asked.
    pub fn carry_out(self) {
        if self.ns == 0 {
            return;
        }
        if self.sleep {
            sleep_until_ns(now_ns() + self.ns);
        } else {
            burn_until_ns(now_ns() + self.ns);
        }
    }
}

/// The stall asked for since the last call (`ns` 0: none); clears it. Lock- and
/// allocation-free: called in the real-time cycle.
pub fn take_stall_request() -> StallRequest {
    let v = STALL_REQUEST_US.swap(0, Ordering::Relaxed);
    StallRequest { ns: (v & !STALL_SLEEP_BIT) * 1000, sleep: v & STALL_SLEEP_BIT != 0 }
}

/// Spins on the CPU until CLOCK_MONOTONIC reaches `t_ns` (a stall the caller is asked to
/// cause; never a way to wait).
pub fn burn_until_ns(t_ns: u64) {
    while now_ns() < t_ns {
        std::hint::spin_loop();
    }
}

/// Puts the calling thread back on SCHED_OTHER: a helper thread of a real-time process (it
/// inherited SCHED_FIFO from its creator) that blocks on I/O and must never compete with the
/// loop. Returns whether the scheduler agreed.
pub fn become_normal_thread() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // Stays libc, as in `setup`. SAFETY: valid sched_param for the calling thread.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) == 0 }
}

/// What a process asks of the scheduler and memory manager.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtRequest {
    /// Pin the calling thread (and its children) to this core.
    pub core: Option<usize>,
    /// SCHED_FIFO at this priority; `None` stays SCHED_OTHER.
    pub fifo_priority: Option<i32>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub lock_memory: bool,
    /// Touch this many bytes of stack so that the loop never faults it in.
    pub prefault_stack_bytes: usize,
    /// Hold `/dev/cpu_dma_latency` at 0 µs (keeps cores out of deep C-states).
    pub cpu_dma_latency_zero: bool,
    /// Fail instead of warning when any of the above is refused.
    pub require: bool,
}

/// What the process actually got — reported in every run's `platform` section.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct RtReport {
    /// Core the thread is pinned to, if pinning succeeded.
    pub core: Option<usize>,
    /// Scheduling policy read back with `sched_getscheduler`: `SCHED_FIFO`, `SCHED_OTHER`, …
    pub policy: String,
    /// Priority read back with `sched_getparam`.
    pub priority: i32,
    /// Whether `mlockall` succeeded.
    pub mlockall: bool,
    /// Whether `/dev/cpu_dma_latency` is held at 0.
    pub cpu_dma_latency_held: bool,
    /// Everything that was refused, in words: the Display of each [`RtWarning`] (a record that
    /// the launcher and reports read back; the typed warnings are [`setup`]'s).
    pub warnings: Vec<String>,
}

/// One part of the real-time set-up that [`setup`] was refused, or that [`preflight`] finds
/// will be. Display is the warning as printed and recorded ([`RtReport::warnings`]). An OS
/// error is kept as its [`rustix::io::Errno`] (Copy + Eq, displayed as `std::io::Error` is).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum RtWarning {
    /// Pinning the thread to `core` failed (no such core, or outside the process's cpuset).
    #[error("pinning to core {core} refused")]
    PinRefused {
        /// The requested core.
        core: usize,
    },
    /// A finite `RLIMIT_MEMLOCK` without CAP_IPC_LOCK: only `mlockall(MCL_CURRENT)` was tried,
    /// as `MCL_FUTURE` would make every later mmap past the limit fail.
    #[error(
        "memory lock limit (RLIMIT_MEMLOCK) is {} KiB: {}; raise it for a fully locked process (ulimit -l unlimited, systemd LimitMEMLOCK=infinity)",
        .limit_bytes / 1024,
        memlock_outcome(*.locked_current)
    )]
    MemlockLimited {
        /// The soft limit, bytes.
        limit_bytes: u64,
        /// Whether the memory mapped at set-up fitted and was locked.
        locked_current: bool,
    },
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` failed.
    #[error("mlockall refused: {errno}")]
    MlockallRefused {
        /// The OS error.
        errno: rustix::io::Errno,
    },
    /// `sched_setscheduler(SCHED_FIFO)` failed (no CAP_SYS_NICE and `RLIMIT_RTPRIO` too low).
    #[error("SCHED_FIFO {priority} refused: {errno}")]
    SchedRefused {
        /// The requested priority.
        priority: i32,
        /// The OS error.
        errno: rustix::io::Errno,
    },
    /// `/dev/cpu_dma_latency` could not be opened for writing.
    #[error("/dev/cpu_dma_latency not available: {errno}")]
    DmaLatencyUnavailable {
        /// The OS error.
        errno: rustix::io::Errno,
    },
    /// Writing 0 to `/dev/cpu_dma_latency` failed.
    #[error("/dev/cpu_dma_latency write refused: {errno}")]
    DmaLatencyWriteRefused {
        /// The OS error.
        errno: rustix::io::Errno,
    },
    /// Preflight: SCHED_FIFO at `priority` will be refused.
    #[error("SCHED_FIFO {priority} needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority} (it is {rtprio})")]
    SchedNeedsPrivilege {
        /// The highest priority the stack asks for.
        priority: i32,
        /// The soft `RLIMIT_RTPRIO`.
        rtprio: u64,
    },
    /// Preflight: a full `mlockall` will be refused.
    #[error("mlockall needs CAP_IPC_LOCK or an unlimited RLIMIT_MEMLOCK (it is {} KiB)", .limit_bytes / 1024)]
    MemlockNeedsPrivilege {
        /// The soft `RLIMIT_MEMLOCK`, bytes.
        limit_bytes: u64,
    },
    /// Preflight: a configured core is not on this machine.
    #[error("core {core} does not exist here ({cores} cores)")]
    NoSuchCore {
        /// The configured core.
        core: usize,
        /// The cores this machine has.
        cores: usize,
    },
}

fn memlock_outcome(locked_current: bool) -> &'static str {
    if locked_current {
        "locked the memory mapped now only, not later mappings (mlockall MCL_CURRENT)"
    } else {
        "the memory mapped now does not fit, nothing locked"
    }
}

/// The warnings as one line, `; `-separated (how refusals are printed and reported).
pub fn join_warnings(warnings: &[RtWarning]) -> String {
    warnings.iter().map(ToString::to_string).collect::<Vec<_>>().join("; ")
}

/// Why the real-time set-up failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum RtSetupError {
    /// The request had `require = true` and these parts were refused (all of them, in the
    /// order they were tried).
    #[error("real-time set-up refused: {}", join_warnings(.warnings))]
    Refused {
        /// What was refused.
        warnings: Vec<RtWarning>,
    },
}

/// The errno of an OS error (`EIO` for the rare `std::io::Error` that carries none).
fn errno_of(e: &std::io::Error) -> rustix::io::Errno {
    rustix::io::Errno::from_io_error(e).unwrap_or(rustix::io::Errno::IO)
}

/// Keeps `/dev/cpu_dma_latency` open for as long as it lives.
#[derive(Debug)]
pub struct RtGuard {
    _dma: Option<std::fs::File>,
}

/// Applies `req` to the calling thread and process. Each refusal is a warning in the report
/// (printed loudly by the caller) or, with `req.require`, an error.
pub fn setup(req: &RtRequest) -> Result<(RtReport, RtGuard), RtSetupError> {
    let mut warnings = Vec::new();
    let mut core = None;
    if let Some(c) = req.core {
        if core_affinity::set_for_current(core_affinity::CoreId { id: c }) {
            core = Some(c);
        } else {
            warnings.push(RtWarning::PinRefused { core: c });
        }
    }
    let mut locked = false;
    if req.lock_memory {
        match memlock_limit() {
            // A finite limit without CAP_IPC_LOCK: MCL_FUTURE would succeed and then make every
            // later mmap past the limit fail (iceoryx2's segments among them). Lock only what
            // is mapped now, if it fits, and say so.
            Some(limit) if !has_capability(CAP_IPC_LOCK) => {
                let locked_current = rustix::mm::mlockall(rustix::mm::MlockAllFlags::CURRENT).is_ok();
                warnings.push(RtWarning::MemlockLimited { limit_bytes: limit, locked_current });
            }
            _ => match rustix::mm::mlockall(rustix::mm::MlockAllFlags::CURRENT | rustix::mm::MlockAllFlags::FUTURE) {
                Ok(()) => locked = true,
                Err(errno) => warnings.push(RtWarning::MlockallRefused { errno }),
            },
        }
    }
    if let Some(prio) = req.fifo_priority {
        let param = libc::sched_param { sched_priority: prio };
        // Stays libc: neither rustix nor nix wraps sched_setscheduler.
        // SAFETY: valid sched_param for the calling thread.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            let errno = errno_of(&std::io::Error::last_os_error());
            warnings.push(RtWarning::SchedRefused { priority: prio, errno });
        }
    }
    if req.prefault_stack_bytes > 0 {
        prefault_stack(req.prefault_stack_bytes);
    }
    let dma = if req.cpu_dma_latency_zero {
        match std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency") {
            Ok(mut f) => match f.write_all(&0i32.to_ne_bytes()) {
                Ok(()) => Some(f),
                Err(e) => {
                    warnings.push(RtWarning::DmaLatencyWriteRefused { errno: errno_of(&e) });
                    None
                }
            },
            Err(e) => {
                warnings.push(RtWarning::DmaLatencyUnavailable { errno: errno_of(&e) });
                None
            }
        }
    } else {
        None
    };
    let (policy, priority) = current_policy();
    let report = RtReport {
        core,
        policy,
        priority,
        mlockall: locked,
        cpu_dma_latency_held: dma.is_some(),
        warnings: warnings.iter().map(ToString::to_string).collect(),
    };
    if req.require && !warnings.is_empty() {
        return Err(RtSetupError::Refused { warnings });
    }
    Ok((report, RtGuard { _dma: dma }))
}

/// `CAP_SYS_NICE`: SCHED_FIFO at any priority.
pub const CAP_SYS_NICE: u32 = 23;
/// `CAP_IPC_LOCK`: lock memory beyond `RLIMIT_MEMLOCK`.
pub const CAP_IPC_LOCK: u32 = 14;

/// Whether the process holds capability `cap` in its effective set (`/proc/self/status`).
pub fn has_capability(cap: u32) -> bool {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|bits| bits & (1 << cap) != 0)
}

/// The soft limit of `resource`, or `None` when unlimited.
fn rlimit(resource: rustix::process::Resource) -> Option<u64> {
    rustix::process::getrlimit(resource).current
}

/// The soft `RLIMIT_MEMLOCK` in bytes, or `None` when unlimited.
pub fn memlock_limit() -> Option<u64> {
    rlimit(rustix::process::Resource::Memlock)
}

/// What the stack's processes will be refused, found before any of them starts: SCHED_FIFO up
/// to `max_priority`, memory locking, and the cores. Empty when everything will be granted.
pub fn preflight(max_priority: i32, cores: &[usize]) -> Vec<RtWarning> {
    let mut refused = Vec::new();
    if !has_capability(CAP_SYS_NICE) {
        let rtprio = rlimit(rustix::process::Resource::Rtprio).unwrap_or(u64::MAX);
        if rtprio < max_priority as u64 {
            refused.push(RtWarning::SchedNeedsPrivilege { priority: max_priority, rtprio });
        }
    }
    if let Some(limit) = memlock_limit().filter(|_| !has_capability(CAP_IPC_LOCK)) {
        refused.push(RtWarning::MemlockNeedsPrivilege { limit_bytes: limit });
    }
    let n = core_affinity::get_core_ids().map_or(0, |ids| ids.len());
    for &c in cores {
        if c >= n {
            refused.push(RtWarning::NoSuchCore { core: c, cores: n });
        }
    }
    refused
}

/// The calling thread's scheduling policy and priority, read back from the kernel.
pub fn current_policy() -> (String, i32) {
    // Stays libc: neither rustix nor nix wraps sched_getscheduler/sched_getparam.
    // SAFETY: plain syscalls on the calling thread, into a valid sched_param.
    let (policy, prio) = unsafe {
        let mut param = libc::sched_param { sched_priority: 0 };
        libc::sched_getparam(0, &mut param);
        (libc::sched_getscheduler(0), param.sched_priority)
    };
    let name = match policy {
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "unknown",
    };
    (name.to_string(), prio)
}

/// Touches `bytes` of stack below the caller so that those pages are resident (and, after
/// `mlockall(MCL_FUTURE)`, stay so).
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 64 * 1024;
    fn touch(remaining: usize) {
        let mut buf = [0u8; CHUNK];
        for i in (0..CHUNK).step_by(4096) {
            // Stays unsafe: std has no safe volatile write, and a plain one may be optimised away.
            // SAFETY: i < CHUNK, so the pointer is inside the local buffer.
            unsafe { std::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
        }
        if remaining > CHUNK {
            touch(remaining - CHUNK);
        }
        std::hint::black_box(&buf);
    }
    touch(bytes);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rustix::io::Errno;

    /// The warnings print (and are recorded) in the words they had as strings.
    #[test]
    fn warnings_keep_their_words() {
        let eperm = std::io::Error::from_raw_os_error(libc::EPERM).to_string();
        assert_eq!(RtWarning::MlockallRefused { errno: Errno::PERM }.to_string(), format!("mlockall refused: {eperm}"));
        assert_eq!(
            RtWarning::SchedRefused { priority: 80, errno: Errno::PERM }.to_string(),
            format!("SCHED_FIFO 80 refused: {eperm}")
        );
        assert_eq!(RtWarning::PinRefused { core: 3 }.to_string(), "pinning to core 3 refused");
        assert_eq!(
            RtWarning::MemlockLimited { limit_bytes: 8 << 20, locked_current: true }.to_string(),
            "memory lock limit (RLIMIT_MEMLOCK) is 8192 KiB: locked the memory mapped now only, not later mappings \
             (mlockall MCL_CURRENT); raise it for a fully locked process (ulimit -l unlimited, systemd LimitMEMLOCK=infinity)"
        );
        assert_eq!(
            RtWarning::MemlockNeedsPrivilege { limit_bytes: 8 << 20 }.to_string(),
            "mlockall needs CAP_IPC_LOCK or an unlimited RLIMIT_MEMLOCK (it is 8192 KiB)"
        );
        let e = RtSetupError::Refused {
            warnings: vec![RtWarning::PinRefused { core: 9 }, RtWarning::NoSuchCore { core: 9, cores: 2 }],
        };
        assert_eq!(
            e.to_string(),
            "real-time set-up refused: pinning to core 9 refused; core 9 does not exist here (2 cores)"
        );
    }
}
