//! What machine a run was measured on: every latency report is stamped with it (kernel,
//! preemption model, CPU, cores, RT throttling), as cyclictest and LinuxCNC's
//! latency-histogram do.

use serde::{Deserialize, Serialize};

/// Facts about the host, read from `uname`, `/proc` and `/sys`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct HostInfo {
    /// Host name.
    pub hostname: String,
    /// `uname -r`.
    pub kernel_release: String,
    /// `uname -v` (names PREEMPT_RT / PREEMPT_DYNAMIC).
    pub kernel_version: String,
    /// `PREEMPT_RT` when `/sys/kernel/realtime` is 1, else what `uname -v` says.
    pub preempt_model: String,
    /// CPU model name.
    pub cpu_model: String,
    /// Online cores.
    pub cores: usize,
    /// Whether the CPU flags include `hypervisor` (a VM).
    pub virtualized: bool,
    /// `/proc/sys/kernel/sched_rt_runtime_us` (−1: RT throttling off).
    pub sched_rt_runtime_us: Option<i64>,
}

/// The machine's online cores (`sysconf(_SC_NPROCESSORS_ONLN)`): not the calling thread's
/// affinity, which `available_parallelism` reports (a pinned launcher sees one).
pub fn online_cores() -> usize {
    // SAFETY: sysconf reads a system value.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    usize::try_from(n).ok().filter(|&n| n > 0).unwrap_or(1)
}

fn read(path: &str) -> Option<String> {
    std::fs::read_to_string(path).ok().map(|s| s.trim().to_string())
}

impl HostInfo {
    /// Reads the facts of this machine.
    pub fn current() -> Self {
        let u = rustix::system::uname();
        let s = |c: &std::ffi::CStr| c.to_string_lossy().into_owned();
        let (release, version, node) = (s(u.release()), s(u.version()), s(u.nodename()));
        let cpuinfo = read("/proc/cpuinfo").unwrap_or_default();
        let cpu_model = cpuinfo
            .lines()
            .find(|l| l.starts_with("model name"))
            .and_then(|l| l.split(':').nth(1))
            .map_or_else(String::new, |s| s.trim().to_string());
        let virtualized =
            cpuinfo.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "hypervisor"));
        let preempt_model = if read("/sys/kernel/realtime").as_deref() == Some("1") || version.contains("PREEMPT_RT") {
            "PREEMPT_RT".to_string()
        } else if version.contains("PREEMPT_DYNAMIC") {
            "PREEMPT_DYNAMIC (not RT)".to_string()
        } else if version.contains("PREEMPT") {
            "PREEMPT (not RT)".to_string()
        } else {
            "none (not RT)".to_string()
        };
        Self {
            hostname: node,
            kernel_release: release,
            kernel_version: version,
            preempt_model,
            cpu_model,
            cores: online_cores(),
            virtualized,
            sched_rt_runtime_us: read("/proc/sys/kernel/sched_rt_runtime_us").and_then(|s| s.parse().ok()),
        }
    }

    /// One line for a report header.
    pub fn one_line(&self) -> String {
        format!(
            "{} | Linux {} {} | {} | {} cores{}",
            self.hostname,
            self.kernel_release,
            self.preempt_model,
            self.cpu_model,
            self.cores,
            if self.virtualized { " | VM" } else { "" }
        )
    }
}

/// Steal time per CPU since boot, ns: the `steal` column of each `cpuN` line of `/proc/stat`
/// (time the hypervisor ran something else while this vCPU wanted to run), in clock ticks of
/// `sysconf(_SC_CLK_TCK)` — so one tick (10 ms at 100 Hz) is its resolution. Empty where the
/// file cannot be read.
pub fn steal_ns_per_cpu() -> std::collections::BTreeMap<usize, u64> {
    let ticks_per_s = rustix::param::clock_ticks_per_second().max(1);
    let text = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    parse_steal(&text, ticks_per_s)
}

fn parse_steal(text: &str, ticks_per_s: u64) -> std::collections::BTreeMap<usize, u64> {
    text.lines()
        .filter_map(|line| {
            let mut f = line.split_whitespace();
            let cpu: usize = f.next()?.strip_prefix("cpu")?.parse().ok()?;
            let steal: u64 = f.nth(7)?.parse().ok()?;
            Some((cpu, steal * 1_000_000_000 / ticks_per_s))
        })
        .collect()
}

/// CPU time (user + system, all threads) a process has used so far, s, from the `utime` and
/// `stime` of `/proc/<pid>/stat` (`None`: this process), in clock ticks (10 ms resolution).
/// `None` once the process is gone.
pub fn cpu_time_s(pid: Option<u32>) -> Option<f64> {
    let path = pid.map_or_else(|| "/proc/self/stat".to_string(), |p| format!("/proc/{p}/stat"));
    let stat = std::fs::read_to_string(path).ok()?;
    // the fields after the command name, which is in parentheses and may hold spaces:
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name
    let f: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / rustix::param::clock_ticks_per_second().max(1) as f64)
}

/// The steal time each CPU gained from `before` to `after` (two [`steal_ns_per_cpu`]), by
/// CPU number as a string (the JSON key).
pub fn steal_delta(
    before: &std::collections::BTreeMap<usize, u64>,
    after: &std::collections::BTreeMap<usize, u64>,
) -> std::collections::BTreeMap<String, u64> {
    after.iter().map(|(cpu, a)| (cpu.to_string(), a.saturating_sub(*before.get(cpu).unwrap_or(a)))).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn steal_is_the_eighth_value_of_each_cpu_line() {
        let text = "cpu  26187 0 2975 23460 473 0 87 44 0 0\ncpu0 12767 0 1257 12485 35 0 23 21 0 0\ncpu1 13419 0 1717 10975 437 0 64 23 0 0\nintr 1 2\n";
        let s = super::parse_steal(text, 100);
        assert_eq!(s.len(), 2, "the aggregate line is not a CPU");
        assert_eq!(s[&0], 210_000_000);
        assert_eq!(s[&1], 230_000_000);
    }
}

/// The platform's own settings that decide what may run on the controller's core, named in
/// the summary's `platform.settings`: the kernel's preemption model, the interrupts allowed
/// there, the unbound workqueues' cpumask, and what `[rt] isolate` changed or was refused.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct PlatformSettings {
    /// The core these settings are about.
    pub controller_core: usize,
    /// The preemption model in use: `/sys/kernel/debug/sched/preempt` (the bracketed one),
    /// else the kernel log's `Dynamic Preempt:` line, else `None`. `none` means kernel code
    /// is not preempted: a task in a system call holds a SCHED_FIFO task off its core.
    pub dynamic_preempt: Option<String>,
    /// Where `dynamic_preempt` was read.
    pub dynamic_preempt_source: String,
    /// `uname -v`.
    pub kernel_version: String,
    /// Interrupts whose affinity includes the controller's core, with their count there.
    pub irqs_on_controller_core: Vec<IrqAffinity>,
    /// `/sys/devices/virtual/workqueue/cpumask` (hex), where unbound kernel work may run.
    pub workqueue_cpumask: Option<String>,
    /// `[rt] isolate`: what was moved off the controller's core, and what was refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub isolate: Option<IsolateOutcome>,
}

/// One interrupt allowed on a core.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct IrqAffinity {
    /// The IRQ number.
    pub irq: u32,
    /// Its name in `/proc/interrupts` (the device's).
    pub name: String,
    /// `/proc/irq/<n>/smp_affinity_list`.
    pub affinity: String,
    /// `/proc/irq/<n>/effective_affinity_list`: where it is delivered now.
    pub effective: String,
    /// Interrupts taken on the core since boot.
    pub count_on_core: u64,
}

/// What `[rt] isolate` did.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct IsolateOutcome {
    /// Settings moved off the controller's core (`irq 36`, `workqueue cpumask`).
    pub moved: Vec<String>,
    /// Settings the kernel refused to change, with its error (`irq 36: EPERM`).
    pub refused: Vec<String>,
    /// Whether every moved setting was put back after the run.
    pub restored: bool,
}

impl PlatformSettings {
    /// Reads the settings that concern `controller_core`.
    pub fn read(controller_core: usize) -> Self {
        let (dynamic_preempt, dynamic_preempt_source) = dynamic_preempt();
        Self {
            controller_core,
            dynamic_preempt,
            dynamic_preempt_source,
            kernel_version: rustix::system::uname().version().to_string_lossy().into_owned(),
            irqs_on_controller_core: irqs_on_core(controller_core),
            workqueue_cpumask: read(WORKQUEUE_CPUMASK),
            isolate: None,
        }
    }
}

const WORKQUEUE_CPUMASK: &str = "/sys/devices/virtual/workqueue/cpumask";

fn dynamic_preempt() -> (Option<String>, String) {
    if let Some(line) = read("/sys/kernel/debug/sched/preempt") {
        // "none voluntary (full) lazy": the one in parentheses is in use
        let current = line.split_whitespace().find_map(|w| w.strip_prefix('(')?.strip_suffix(')').map(str::to_string));
        if current.is_some() {
            return (current, "/sys/kernel/debug/sched/preempt".into());
        }
    }
    match kernel_log_value("Dynamic Preempt:") {
        Some(v) => (Some(v), "kernel log (/dev/kmsg)".into()),
        None => (None, "unknown (no debugfs sched/preempt, no Dynamic Preempt line in the kernel log)".into()),
    }
}

/// The rest of the first kernel log line containing `key`, read from `/dev/kmsg` without
/// blocking (root).
fn kernel_log_value(key: &str) -> Option<String> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open("/dev/kmsg").ok()?;
    let mut buf = vec![0u8; 8192];
    // one record per read; the log since boot, until EAGAIN (at most 100 000 records)
    for _ in 0..100_000 {
        let n = match f.read(&mut buf) {
            Ok(0) => return None,
            Ok(n) => n,
            Err(e) if e.raw_os_error() == Some(libc::EPIPE) => continue, // overwritten record
            Err(_) => return None,
        };
        let record = String::from_utf8_lossy(&buf[..n]);
        let message = record.split_once(';').map_or(&*record, |(_, m)| m);
        if let Some(i) = message.find(key) {
            return Some(message[i + key.len()..].lines().next().unwrap_or("").trim().to_string());
        }
    }
    None
}

/// Whether the list `0-1,3` names `core`.
pub fn cpu_list_contains(list: &str, core: usize) -> bool {
    list.trim().split(',').filter(|p| !p.is_empty()).any(|part| match part.split_once('-') {
        Some((a, b)) => matches!((a.parse::<usize>(), b.parse::<usize>()), (Ok(a), Ok(b)) if (a..=b).contains(&core)),
        None => part.parse::<usize>() == Ok(core),
    })
}

fn irqs_on_core(core: usize) -> Vec<IrqAffinity> {
    let interrupts = read("/proc/interrupts").unwrap_or_default();
    let mut lines = interrupts.lines();
    let cpus: Vec<String> = lines.next().unwrap_or("").split_whitespace().map(str::to_string).collect();
    let column = cpus.iter().position(|c| *c == format!("CPU{core}"));
    let mut out = Vec::new();
    for line in lines {
        let Some((irq, rest)) = line.trim_start().split_once(':') else { continue };
        let Ok(irq) = irq.parse::<u32>() else { continue };
        let Some(affinity) = read(&format!("/proc/irq/{irq}/smp_affinity_list")) else { continue };
        if !cpu_list_contains(&affinity, core) {
            continue;
        }
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let count_on_core = column.and_then(|c| fields.get(c)).and_then(|v| v.parse().ok()).unwrap_or(0);
        let name = fields.get(cpus.len()..).map_or(String::new(), |f| f.join(" "));
        let effective = read(&format!("/proc/irq/{irq}/effective_affinity_list")).unwrap_or_default();
        out.push(IrqAffinity { irq, name, affinity, effective, count_on_core });
    }
    out
}

/// `[rt] isolate`: the interrupts and unbound workqueues moved off the controller's core for
/// as long as this lives, and put back when it is dropped.
#[derive(Debug)]
pub struct Isolation {
    undo: Vec<(String, String)>,
    outcome: IsolateOutcome,
}

impl Isolation {
    /// Moves every interrupt allowed on `core` to the other online cores, and the unbound
    /// workqueue cpumask likewise; each refusal is recorded, not fatal (a VM's hypervisor or
    /// a container may refuse all of them).
    pub fn apply(core: usize) -> Self {
        let online = online_cores();
        let others: Vec<usize> = (0..online).filter(|&c| c != core).collect();
        let mut me = Self { undo: Vec::new(), outcome: IsolateOutcome::default() };
        if others.is_empty() {
            me.outcome.refused.push(format!("core {core} is the only core: nothing to move to"));
            return me;
        }
        let list = others.iter().map(ToString::to_string).collect::<Vec<_>>().join(",");
        for irq in irqs_on_core(core) {
            let path = format!("/proc/irq/{}/smp_affinity_list", irq.irq);
            me.set(&path, &irq.affinity, &list, &format!("irq {}", irq.irq));
        }
        if let Some(mask) = read(WORKQUEUE_CPUMASK) {
            let without: u64 = others.iter().map(|&c| 1u64 << c).sum();
            me.set(WORKQUEUE_CPUMASK, &mask, &format!("{without:x}"), "workqueue cpumask");
        }
        me
    }

    fn set(&mut self, path: &str, before: &str, value: &str, what: &str) {
        match std::fs::write(path, value) {
            Ok(()) => {
                self.undo.push((path.to_string(), before.to_string()));
                self.outcome.moved.push(what.to_string());
            }
            Err(e) => {
                let errno = e.raw_os_error().map(|n| rustix::io::Errno::from_raw_os_error(n).to_string());
                self.outcome.refused.push(format!("{what}: {}", errno.unwrap_or_else(|| e.to_string())));
            }
        }
    }

    /// What was moved and refused so far.
    pub fn outcome(&self) -> &IsolateOutcome {
        &self.outcome
    }

    /// Puts everything back; the outcome, with `restored`.
    pub fn restore(mut self) -> IsolateOutcome {
        let mut restored = true;
        for (path, before) in std::mem::take(&mut self.undo) {
            restored &= std::fs::write(&path, before).is_ok();
        }
        self.outcome.restored = restored;
        std::mem::take(&mut self.outcome)
    }
}

impl Drop for Isolation {
    fn drop(&mut self) {
        for (path, before) in &self.undo {
            let _ = std::fs::write(path, before);
        }
    }
}

#[cfg(test)]
mod settings_tests {
    use super::*;

    #[test]
    fn cpu_lists_name_ranges_and_singles() {
        assert!(cpu_list_contains("0-1", 1));
        assert!(cpu_list_contains("0,2-3", 3));
        assert!(!cpu_list_contains("0,2-3", 1));
        assert!(!cpu_list_contains("", 0));
    }
}
