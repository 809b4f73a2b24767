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
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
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
