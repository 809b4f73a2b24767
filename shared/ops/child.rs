//! The processes `finstack` starts and must be able to stop again: the stack's services
//! (`finstack run`), the bench's stress-ng and cyclictest, and the tests' processes.
//!
//! Each child gets its own process group, so that a terminal's Ctrl-C reaches only the parent,
//! which then stops the children in an order of its choosing (the controller before the valve
//! driver, so that the valves vent before the plant and logger go), and so that a load
//! generator's workers can be stopped together with it. Each child also gets a parent-death
//! signal, so that a crashed parent leaves nothing running on the controller's core. Linux
//! sends that signal when the spawning *thread* exits: spawn from a thread that outlives the
//! child (the supervising one).

use std::io;
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

use rustix::process::Pid;
pub use rustix::process::Signal;

/// How often a stop looks for the exit: short, because the shutdown order waits on it once per
/// process.
const POLL: Duration = Duration::from_millis(5);

/// Spawns `cmd` as the leader of a new process group; it gets `death_signal` when the spawning
/// thread exits.
pub fn spawn(cmd: &mut Command, death_signal: Signal) -> io::Result<Child> {
    spawn_with(cmd, death_signal, || Ok(()))
}

/// [`spawn`], running `in_child` in the child after the fork, before the exec (e.g. to keep an
/// fd open across the exec). `in_child` must be async-signal-safe: no allocation, no locks.
pub fn spawn_with(
    cmd: &mut Command,
    death_signal: Signal,
    in_child: impl Fn() -> io::Result<()> + Send + Sync + 'static,
) -> io::Result<Child> {
    // SAFETY: between fork and exec the hook makes two raw system calls (prctl, setpgid), which
    // are async-signal-safe, and runs `in_child`, whose contract is the same.
    unsafe {
        cmd.pre_exec(move || {
            rustix::process::set_parent_process_death_signal(Some(death_signal))?;
            rustix::process::setpgid(None, None)?;
            in_child()
        });
    }
    cmd.spawn()
}

/// Sends `sig` to the child alone.
pub fn signal(child: &Child, sig: Signal) -> io::Result<()> {
    Ok(rustix::process::kill_process(Pid::from_child(child), sig)?)
}

/// Sends `sig` to the child's process group: the child and whatever it started that did not
/// leave the group.
pub fn signal_group(child: &Child, sig: Signal) -> io::Result<()> {
    Ok(rustix::process::kill_process_group(Pid::from_child(child), sig)?)
}

/// What [`stop`] signals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// The child alone: its own shutdown stops what it started (a stack service).
    Process,
    /// The child's process group: workers that would outlive their parent (stress-ng).
    Group,
}

/// How [`stop`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// The child exited, by itself or on SIGTERM, with this status.
    Exited(ExitStatus),
    /// The child ignored SIGTERM for the whole timeout and was killed; the status, if reaped.
    Killed(Option<ExitStatus>),
}

/// Stops a child: SIGTERM, up to `timeout` for it to exit, SIGKILL if it has not, then reaps
/// it. With [`Target::Group`] both signals go to the group, and the SIGKILL goes in any case,
/// since workers may outlive a leader that exited on time.
pub fn stop(child: &mut Child, target: Target, timeout: Duration) -> Stopped {
    let exited = match target {
        Target::Process => match child.try_wait() {
            Ok(Some(status)) => return Stopped::Exited(status),
            _ => {
                let _ = signal(child, Signal::TERM);
                wait_timeout(child, timeout)
            }
        },
        Target::Group => {
            let _ = signal_group(child, Signal::TERM);
            let exited = wait_timeout(child, timeout);
            let _ = signal_group(child, Signal::KILL);
            exited
        }
    };
    match exited {
        Some(status) => Stopped::Exited(status),
        None => Stopped::Killed(kill(child)),
    }
}

/// Kills the child at once (SIGKILL) and reaps it.
pub fn kill(child: &mut Child) -> Option<ExitStatus> {
    let _ = child.kill();
    child.wait().ok()
}

/// Waits up to `timeout` for the child to exit; `None` if it is still running.
pub fn wait_timeout(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
    let end = Instant::now() + timeout;
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        if Instant::now() >= end {
            return None;
        }
        std::thread::sleep(POLL);
    }
}
