//! Debian's `cyclictest` (rt-tests) beside the built-in baseline: an external cross-check that
//! the baseline measures the machine, not itself. It is optional; without it the bench says
//! so and reports the built-in baseline alone.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::child::{self, Signal, Target};
use crate::launcher::STOP_TIMEOUT;
use finstack_config::Config;
use finstack_rt::latency::LatencyHistogram;
use finstack_rt::termination_requested;

/// Whether cyclictest is installed; says on stderr what its absence means.
pub(super) fn available() -> bool {
    let found = super::which("cyclictest").is_some();
    if !found {
        eprintln!("finstack bench: cyclictest is not installed (apt-get install rt-tests): reporting the built-in baseline only");
    }
    found
}

/// A cyclictest measuring one baseline phase; stopped on drop if it is still running.
pub(super) struct Cyclictest {
    child: Child,
    json: PathBuf,
}

impl Cyclictest {
    /// Starts cyclictest on the controller's core and priority at the loop's period for
    /// `duration_s`, writing its histogram to `json`. `None` if it is not installed or does not
    /// start.
    pub(super) fn start(cfg: &Config, period_ns: u64, duration_s: f64, json: &Path) -> Option<Self> {
        let bin = super::which("cyclictest")?;
        let mut cmd = Command::new(bin);
        cmd.args([
            "-m",
            "-q",
            "-p",
            &cfg.rt.controller_priority.to_string(),
            "-a",
            &cfg.rt.controller_core.to_string(),
        ])
        .args(["-i", &(period_ns / 1000).max(1).to_string(), "-D", &format!("{}", duration_s.ceil() as u64)])
        .args(["-h", "60000"])
        .arg(format!("--json={}", json.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null());
        let child = child::spawn(&mut cmd, Signal::KILL).ok()?;
        Some(Self { child, json: json.to_path_buf() })
    }

    /// Waits for the end of its run and reads its histogram (µs resolution). It runs in a
    /// process group of its own, out of reach of a terminal's Ctrl-C: a stop request stops it.
    pub(super) fn finish(&mut self) -> Option<LatencyHistogram> {
        while child::wait_timeout(&mut self.child, Duration::from_millis(50)).is_none() {
            if termination_requested() {
                child::stop(&mut self.child, Target::Process, STOP_TIMEOUT);
            }
        }
        read_cyclictest_json(&self.json)
    }
}

impl Drop for Cyclictest {
    fn drop(&mut self) {
        child::stop(&mut self.child, Target::Process, STOP_TIMEOUT);
    }
}

/// Reads cyclictest's JSON histogram (µs buckets; overflows are counted at its exact max).
pub fn read_cyclictest_json(path: &Path) -> Option<LatencyHistogram> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    let thread = v.get("thread")?.get("0")?;
    let mut h = LatencyHistogram::new();
    let mut in_hist = 0;
    for (us, n) in thread.get("histogram")?.as_object()? {
        let (us, n) = (us.parse::<u64>().ok()?, n.as_u64()?);
        h.record_n(us * 1000, n);
        in_hist += n;
    }
    let cycles = thread.get("cycles")?.as_u64()?;
    let max_us = thread.get("max")?.as_u64()?;
    if cycles > in_hist {
        h.record_n(max_us * 1000, cycles - in_hist);
    }
    Some(h)
}
