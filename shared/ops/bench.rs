//! `finstack bench`: the deadline evidence. In one run, on the controller's core and policy:
//!
//! 1. a **platform baseline** per pair: the bare timer loop of [`crate::ops::baseline`] and, when
//!    rt-tests is installed, Debian's `cyclictest` beside it as an external cross-check;
//! 2. the **full stack** (`finstack run` with the plant in freerun mode) at `--rate`;
//! 3. baseline/stack **pairs** alternating, so that drift of the machine shows in both, with
//!    stack/baseline ratios computed pair by pair;
//! 4. optional **load** from `stress-ng`, started and stopped by the bench;
//! 5. the **IPC hop** comparison of [`crate::ops::ipc_bench`].
//!
//! Every phase lasts `--duration` seconds. Outputs: one `.hgrm` per measure and phase, merged
//! `.hgrm` per measure, `bench.json` with the side-by-side table, and the percentile plot.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::{Config, PlantMode};
use crate::data::summary::DeadlineSection;
use crate::ops::baseline::run_timer_baseline;
use crate::ops::ipc_bench::HopResult;
use crate::ops::launcher::{run_stack, RunOptions};
use crate::rt::latency::{read_hist_file, write_hgrm_files, LatencyFigures, LatencyHistogram, Outlier};
use crate::rt::platform::HostInfo;
use crate::rt::{termination_requested, RtReport};

/// Load profiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Load {
    /// No load generator.
    None,
    /// `stress-ng --cpu 2`.
    Cpu,
    /// `stress-ng` with cpu, vm, io, timer and context-switch stressors.
    Mixed,
}

impl std::fmt::Display for Load {
    /// The name as on the command line and in `bench.json`: `none`, `cpu`, `mixed`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Load::None => "none",
            Load::Cpu => "cpu",
            Load::Mixed => "mixed",
        })
    }
}

impl Load {
    /// The stress-ng arguments of this profile (without `--timeout`).
    pub fn stress_args(self) -> &'static [&'static str] {
        match self {
            Load::None => &[],
            Load::Cpu => &["--cpu", "2"],
            Load::Mixed => {
                &["--cpu", "2", "--vm", "1", "--vm-bytes", "256M", "--io", "1", "--timer", "1", "--switch", "1"]
            }
        }
    }
}

/// What to benchmark.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Output directory.
    pub out: PathBuf,
    /// Length of every phase, s.
    pub duration_s: f64,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Load profile.
    pub load: Load,
    /// Baseline/stack pairs.
    pub pairs: u32,
    /// Samples per transport in the IPC comparison (0 skips it).
    pub ipc_samples: u64,
    /// Send rate of the IPC comparison, Hz.
    pub ipc_rate_hz: f64,
    /// The `finstack` executable (the binaries of the stack are beside it).
    pub finstack_exe: PathBuf,
    /// Show progress.
    pub progress: bool,
}

/// Why a bench failed.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A stack phase failed.
    #[error("stack phase {pair}: {source}")]
    Stack {
        /// Pair number.
        pair: u32,
        /// Why.
        source: crate::ops::launcher::RunError,
    },
    /// The baseline could not get its scheduling (with `require_rt`).
    #[error("baseline: {0}")]
    Baseline(#[from] crate::rt::RtSetupError),
    /// The IPC comparison failed.
    #[error(transparent)]
    Ipc(#[from] crate::ops::ipc_bench::IpcBenchError),
    /// Reading or writing results failed.
    #[error("{path}: {detail}")]
    Output {
        /// File.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
    /// Stopped by SIGINT/SIGTERM.
    #[error("interrupted")]
    Interrupted,
}

fn out_err(path: &Path, e: impl std::fmt::Display) -> BenchError {
    BenchError::Output { path: path.to_path_buf(), detail: e.to_string() }
}

/// A measure's figures in `bench.json`: the latency figures plus misses per million cycles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeasureFigures {
    /// Latency figures, ns.
    #[serde(flatten)]
    pub latency: LatencyFigures,
    /// Values above the deadline (deadline-bound measures only, see [`DEADLINE_MEASURES`]).
    pub misses: u64,
    /// `misses` per million values.
    pub misses_per_million: f64,
}

/// The measures a deadline applies to (DESIGN.md §3); for the others `misses` is 0.
pub const DEADLINE_MEASURES: [&str; 6] = ["wake", "response", "actuation", "wake_co", "response_co", "cyclictest"];

impl MeasureFigures {
    fn of(h: &LatencyHistogram, deadline_ns: u64, measure: &str) -> Self {
        let f = h.figures();
        let misses = if DEADLINE_MEASURES.contains(&measure) {
            h.histogram().count_between(deadline_ns + 1, crate::rt::latency::HIGHEST_NS)
        } else {
            0
        };
        let mpm = if f.count == 0 { 0.0 } else { misses as f64 * 1e6 / f.count as f64 };
        Self { latency: f, misses, misses_per_million: mpm }
    }
}

/// One phase of the bench.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Phase {
    /// Pair number from 1.
    pub pair: u32,
    /// `baseline` or `stack`.
    pub kind: String,
    /// Per measure.
    pub measures: BTreeMap<String, MeasureFigures>,
    /// Releases skipped.
    pub skipped_periods: u64,
    /// Late cycles by number.
    pub miss_events: Vec<Outlier>,
    /// cyclictest's figures for the same phase (baseline phases, when installed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cyclictest: Option<MeasureFigures>,
    /// Where the phase's files are.
    pub dir: String,
}

/// Stack/baseline ratios of one pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairRatios {
    /// Pair number.
    pub pair: u32,
    /// stack wake p50 / baseline wake p50.
    pub wake_p50: f64,
    /// stack wake p99 / baseline wake p99.
    pub wake_p99: f64,
    /// stack wake p99.9 / baseline wake p99.9.
    pub wake_p999: f64,
}

/// The external tools the bench used, and whether they were there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tools {
    /// The load profile asked for.
    pub load: Load,
    /// The stress-ng command run, or why none was.
    pub stress_ng: String,
    /// Whether cyclictest was found.
    pub cyclictest_available: bool,
}

/// `bench.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// Config name.
    pub config: String,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Period, ns.
    pub period_ns: u64,
    /// Deadline, ns.
    pub deadline_ns: u64,
    /// Length of each phase, s.
    pub phase_duration_s: f64,
    /// Pairs.
    pub pairs: u32,
    /// Load and tools.
    pub tools: Tools,
    /// The host.
    pub host: HostInfo,
    /// Scheduling obtained: `baseline` and each stack process.
    pub scheduling: BTreeMap<String, RtReport>,
    /// Every phase.
    pub phases: Vec<Phase>,
    /// Merged over all pairs: measure → {"baseline"|"stack"|"cyclictest"} → figures.
    pub table: BTreeMap<String, BTreeMap<String, MeasureFigures>>,
    /// Pair-by-pair ratios.
    pub ratios: Vec<PairRatios>,
    /// The IPC hop comparison.
    pub ipc: Vec<HopResult>,
    /// Wall time of the whole bench, s.
    pub wall_time_s: f64,
}

fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?.to_str()?.split(':').map(|d| Path::new(d).join(name)).find(|p| p.is_file())
}

/// A running stress-ng, stopped (with its workers) on drop.
struct LoadGenerator {
    child: Child,
}

impl LoadGenerator {
    fn start(load: Load, timeout_s: u64) -> (Option<Self>, String) {
        if load == Load::None {
            return (None, "none".into());
        }
        let Some(bin) = which("stress-ng") else {
            let msg = "stress-ng is not installed (apt-get install stress-ng): running WITHOUT load".to_string();
            eprintln!("finstack bench: {msg}");
            return (None, msg);
        };
        let mut cmd = Command::new(&bin);
        cmd.args(load.stress_args()).args(["--timeout", &format!("{timeout_s}s"), "--quiet"]);
        let described = format!("{} {} --timeout {timeout_s}s", bin.display(), load.stress_args().join(" "));
        cmd.stdout(Stdio::null()).stderr(Stdio::null()).stdin(Stdio::null());
        use std::os::unix::process::CommandExt;
        // SAFETY: setpgid/prctl are async-signal-safe; the group lets us stop every worker.
        unsafe {
            cmd.pre_exec(|| {
                libc::setpgid(0, 0);
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        match cmd.spawn() {
            Ok(child) => (Some(Self { child }), described),
            Err(e) => {
                let msg = format!("stress-ng failed to start ({e}): running WITHOUT load");
                eprintln!("finstack bench: {msg}");
                (None, msg)
            }
        }
    }
}

impl Drop for LoadGenerator {
    fn drop(&mut self) {
        let pgid = self.child.id() as libc::pid_t;
        // SAFETY: signals to the process group we created.
        unsafe { libc::kill(-pgid, libc::SIGTERM) };
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            if let Ok(Some(_)) = self.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        // SAFETY: as above; workers that ignored SIGTERM.
        unsafe { libc::kill(-pgid, libc::SIGKILL) };
        let _ = self.child.wait();
    }
}

/// Runs cyclictest for one phase; returns its wake histogram (µs resolution).
fn start_cyclictest(cfg: &Config, period_ns: u64, duration_s: f64, json: &Path) -> Option<Child> {
    let bin = which("cyclictest")?;
    Command::new(bin)
        .args(["-m", "-q", "-p", &cfg.rt.controller_priority.to_string(), "-a", &cfg.rt.controller_core.to_string()])
        .args(["-i", &(period_ns / 1000).max(1).to_string(), "-D", &format!("{}", duration_s.ceil() as u64)])
        .args(["-h", "60000"])
        .arg(format!("--json={}", json.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .ok()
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

struct Progress {
    enabled: bool,
    start: Instant,
    total_s: f64,
}

impl Progress {
    fn phase(&self, what: &str) {
        if !self.enabled {
            return;
        }
        let elapsed = self.start.elapsed().as_secs_f64();
        let frac = (elapsed / self.total_s).min(1.0);
        if std::io::stderr().is_terminal() {
            let bar = "#".repeat((frac * 30.0) as usize);
            eprintln!("[{bar:<30}] {:>3.0} %  {what}", frac * 100.0);
        } else {
            eprintln!("finstack bench: {:.0} % ({elapsed:.0} s of ~{:.0} s): {what}", frac * 100.0, self.total_s);
        }
    }
}

/// Runs the bench and writes `opts.out`.
pub fn run_bench(cfg: &Config, opts: &BenchOptions) -> Result<BenchReport, BenchError> {
    let wall = Instant::now();
    std::fs::create_dir_all(&opts.out).map_err(|e| out_err(&opts.out, e))?;
    let mut cfg = cfg.clone();
    cfg.loop_.period_s = 1.0 / opts.rate_hz;
    cfg.loop_.deadline_s = cfg.loop_.deadline_s.filter(|d| *d <= cfg.loop_.period_s);
    cfg.loop_.duration_s = opts.duration_s;
    cfg.plant.mode = PlantMode::Freerun;
    cfg.plant.rate_hz = opts.rate_hz;
    let period_ns = cfg.loop_.period_ns();
    let deadline_ns = cfg.loop_.deadline_ns();
    let cycles = cfg.loop_.cycles();
    let config_path = opts.out.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml_string()).map_err(|e| out_err(&config_path, e))?;

    let ipc_s = opts.ipc_samples as f64 / opts.ipc_rate_hz * 4.0 + 2.0;
    let total_s = opts.duration_s * 2.0 * f64::from(opts.pairs) + 3.0 * f64::from(opts.pairs) + ipc_s;
    let progress = Progress { enabled: opts.progress, start: wall, total_s };
    let (load, stress_ng) = LoadGenerator::start(opts.load, total_s.ceil() as u64 + 30);
    let cyclictest_available = which("cyclictest").is_some();
    if !cyclictest_available {
        eprintln!("finstack bench: cyclictest is not installed (apt-get install rt-tests): reporting the built-in baseline only");
    }
    if load.is_some() {
        std::thread::sleep(Duration::from_secs(1)); // let the load ramp up
    }
    let request = crate::stack::process::Role::Controller.rt_request(&cfg);
    let mut phases = Vec::new();
    let mut merged: BTreeMap<(String, String), LatencyHistogram> = BTreeMap::new();
    let mut scheduling = BTreeMap::new();
    let mut ratios = Vec::new();
    for pair in 1..=opts.pairs {
        if termination_requested() {
            return Err(BenchError::Interrupted);
        }
        // --- baseline
        progress.phase(&format!("pair {pair}/{}: platform baseline", opts.pairs));
        let bdir = opts.out.join(format!("pair-{pair}-baseline"));
        std::fs::create_dir_all(&bdir).map_err(|e| out_err(&bdir, e))?;
        let ct_json = bdir.join("cyclictest.json");
        let ct = start_cyclictest(&cfg, period_ns, opts.duration_s, &ct_json);
        let base = run_timer_baseline(&request, period_ns, deadline_ns, cycles)?;
        let ct_hist = ct.and_then(|mut c| c.wait().ok()).and_then(|_| read_cyclictest_json(&ct_json));
        let mut named = vec![("wake", base.wake.clone())];
        if let Some(h) = &ct_hist {
            named.push(("cyclictest", h.clone()));
        }
        write_hgrm_files(&bdir, &named).map_err(|e| out_err(&bdir, e))?;
        let hlog = bdir.join("wake.hlog");
        let comment = format!("finstack bench pair {pair}: platform baseline wake (ns), 1 s intervals");
        if !base.samples.is_empty() {
            crate::rt::latency::write_interval_log(
                &hlog,
                &base.samples,
                crate::stack::logger::epoch_offset_ns(),
                &comment,
            )
            .map_err(|e| out_err(&hlog, e))?;
        }
        scheduling.insert("baseline".to_string(), base.rt.clone());
        let mut measures = BTreeMap::new();
        measures.insert("wake".to_string(), MeasureFigures::of(&base.wake, deadline_ns, "wake"));
        merge(&mut merged, "wake", "baseline", &base.wake);
        if let Some(h) = &ct_hist {
            merge(&mut merged, "wake", "cyclictest", h);
        }
        let base_wake = base.wake.figures();
        phases.push(Phase {
            pair,
            kind: "baseline".into(),
            measures,
            skipped_periods: base.skipped_periods,
            miss_events: base.miss_events.clone(),
            cyclictest: ct_hist.as_ref().map(|h| MeasureFigures::of(h, deadline_ns, "cyclictest")),
            dir: bdir.display().to_string(),
        });

        // --- stack
        progress.phase(&format!("pair {pair}/{}: full stack at {} Hz", opts.pairs, opts.rate_hz));
        let sdir = opts.out.join(format!("pair-{pair}-stack"));
        let mut scfg = cfg.clone();
        scfg.name = format!("{}-bench-{pair}", cfg.name);
        let run_opts =
            RunOptions { out: sdir.clone(), exe: opts.finstack_exe.clone(), progress: false, ..RunOptions::default() };
        let summary = run_stack(&scfg, &run_opts).map_err(|source| BenchError::Stack { pair, source })?;
        let mut measures = BTreeMap::new();
        for m in ["wake", "compute", "response", "actuation", "state_age", "wake_co", "response_co"] {
            let path = sdir.join(format!("{m}.hist"));
            let h = read_hist_file(&path).map_err(|e| out_err(&path, e))?;
            measures.insert(m.to_string(), MeasureFigures::of(&h, deadline_ns, m));
            merge(&mut merged, m, "stack", &h);
        }
        write_stack_interval_logs(&sdir, pair)?;
        let hop = hop_histogram(&sdir);
        if let Some(h) = &hop {
            measures.insert("hop".to_string(), MeasureFigures::of(h, deadline_ns, "hop"));
            merge(&mut merged, "hop", "stack", h);
            write_hgrm_files(&sdir, &[("hop", h.clone())]).map_err(|e| out_err(&sdir, e))?;
        }
        let deadline: DeadlineSection =
            summary.deadline.ok_or_else(|| out_err(&sdir, "summary.json has no deadline section"))?;
        if let Some(p) = summary.platform {
            scheduling.extend(p.processes);
        }
        let sw = measures["wake"].latency;
        let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        ratios.push(PairRatios {
            pair,
            wake_p50: ratio(sw.p50, base_wake.p50),
            wake_p99: ratio(sw.p99, base_wake.p99),
            wake_p999: ratio(sw.p999, base_wake.p999),
        });
        phases.push(Phase {
            pair,
            kind: "stack".into(),
            measures,
            skipped_periods: deadline.skipped_periods,
            miss_events: deadline.miss_events,
            cyclictest: None,
            dir: sdir.display().to_string(),
        });
    }

    let mut ipc = Vec::new();
    if opts.ipc_samples > 0 {
        progress.phase("IPC hop comparison");
        ipc = crate::ops::ipc_bench::compare(
            &cfg,
            &config_path,
            &opts.finstack_exe,
            opts.ipc_samples,
            opts.ipc_rate_hz,
            &opts.out.join("ipc"),
        )?;
    }
    drop(load);
    if let Err(e) = crate::wire::ipc::clean_up_domain(&cfg.ipc.prefix) {
        eprintln!("finstack bench: warning: iceoryx2 clean-up of prefix {:?}: {e}", cfg.ipc.prefix);
    }

    let mut table: BTreeMap<String, BTreeMap<String, MeasureFigures>> = BTreeMap::new();
    let mut merged_named = Vec::new();
    for ((measure, kind), h) in &merged {
        let m = if kind == "cyclictest" { "cyclictest" } else { measure.as_str() };
        table.entry(measure.clone()).or_default().insert(kind.clone(), MeasureFigures::of(h, deadline_ns, m));
        merged_named.push((format!("{measure}-{kind}"), h.clone()));
    }
    let named: Vec<(&str, LatencyHistogram)> = merged_named.iter().map(|(n, h)| (n.as_str(), h.clone())).collect();
    write_hgrm_files(&opts.out, &named).map_err(|e| out_err(&opts.out, e))?;
    let report = BenchReport {
        config: cfg.name.clone(),
        rate_hz: opts.rate_hz,
        period_ns,
        deadline_ns,
        phase_duration_s: opts.duration_s,
        pairs: opts.pairs,
        tools: Tools { load: opts.load, stress_ng, cyclictest_available },
        host: HostInfo::current(),
        scheduling,
        phases,
        table,
        ratios,
        ipc,
        wall_time_s: wall.elapsed().as_secs_f64(),
    };
    crate::stack::process::write_report(&opts.out, "bench.json", &report).map_err(|e| out_err(&opts.out, e))?;
    write_percentile_plot(&opts.out, &report)?;
    Ok(report)
}

/// `bench-percentiles.svg/.png`: the platform baseline beside the stack, with the deadline.
fn write_percentile_plot(dir: &Path, r: &BenchReport) -> Result<(), BenchError> {
    let wanted = [
        ("wake-baseline", "wake, platform baseline"),
        ("wake-cyclictest", "wake, cyclictest"),
        ("wake-stack", "wake, stack"),
        ("response-stack", "response, stack"),
        ("actuation-stack", "actuation, stack"),
    ];
    let mut parsed = Vec::new();
    for (file, label) in wanted {
        let path = dir.join(format!("{file}.hgrm"));
        if let Ok(text) = std::fs::read_to_string(&path) {
            parsed.push((label, crate::rt::latency::parse_hgrm(&text).map_err(|e| out_err(&path, e))?));
        }
    }
    let curves: Vec<(&str, &crate::rt::latency::Hgrm)> = parsed.iter().map(|(l, h)| (*l, h)).collect();
    let title = format!(
        "{} at {} Hz, load {}: baseline vs stack ({} × {:.0} s)",
        r.config, r.rate_hz, r.tools.load, r.pairs, r.phase_duration_s
    );
    let (svg, png) = (dir.join("bench-percentiles.svg"), dir.join("bench-percentiles.png"));
    crate::view::plot::percentile_plot(&title, &curves, Some(r.deadline_ns as f64 / 1000.0), &svg, &png)
        .map_err(|e| out_err(&svg, e))
}

fn merge(merged: &mut BTreeMap<(String, String), LatencyHistogram>, measure: &str, kind: &str, h: &LatencyHistogram) {
    merged.entry((measure.to_string(), kind.to_string())).or_default().add(h);
}

/// One `<measure>.hlog` (1 s interval histograms) per stack measure of a bench phase, built
/// after the run from the per-cycle stamps of its recording (telemetry: release, wake,
/// publish, state time; valve: applied), so nothing is added to the real-time loops.
fn write_stack_interval_logs(run_dir: &Path, pair: u32) -> Result<(), BenchError> {
    let mut series: BTreeMap<&str, Vec<(u64, u64)>> = BTreeMap::new();
    let from_command = u64::from(crate::wire::samples::valve_flags::FROM_COMMAND);
    for m in crate::stack::logger::read_run_recording(run_dir) {
        match m.topic.as_str() {
            "telemetry" => {
                let (release, wake, publish) = (m.u64("release_ns"), m.u64("wake_ns"), m.u64("publish_ns"));
                series.entry("wake").or_default().push((release, wake.saturating_sub(release)));
                series.entry("compute").or_default().push((release, publish.saturating_sub(wake)));
                series.entry("response").or_default().push((release, publish.saturating_sub(release)));
                let state = m.u64("state_sample_ns");
                if state > 0 {
                    series.entry("state_age").or_default().push((release, release.saturating_sub(state)));
                }
            }
            "valve" if m.u64("flags") & from_command != 0 => {
                let release = m.u64("release_ns");
                series.entry("actuation").or_default().push((release, m.u64("applied_ns").saturating_sub(release)));
            }
            _ => {}
        }
    }
    let offset = crate::stack::logger::epoch_offset_ns();
    for (measure, samples) in &series {
        let path = run_dir.join(format!("{measure}.hlog"));
        let comment = format!("finstack bench pair {pair}: stack {measure} (ns), 1 s intervals, from the recording");
        crate::rt::latency::write_interval_log(&path, samples, offset, &comment).map_err(|e| out_err(&path, e))?;
    }
    Ok(())
}

/// command published → valve output applied, per cycle, from a run's recording: the IPC
/// hop plus the valve driver's wake-up.
fn hop_histogram(run_dir: &Path) -> Option<LatencyHistogram> {
    let mut published: BTreeMap<u64, u64> = BTreeMap::new();
    let mut applied: Vec<(u64, u64)> = Vec::new();
    let from_command = u64::from(crate::wire::samples::valve_flags::FROM_COMMAND);
    for m in crate::stack::logger::read_run_recording(run_dir) {
        match m.topic.as_str() {
            "telemetry" => {
                published.insert(m.u64("k"), m.u64("publish_ns"));
            }
            "valve" if m.u64("flags") & from_command != 0 => applied.push((m.u64("command_k"), m.u64("applied_ns"))),
            _ => {}
        }
    }
    let mut h = LatencyHistogram::new();
    for (k, a) in applied {
        if let Some(p) = published.get(&k) {
            h.record(a.saturating_sub(*p));
        }
    }
    (!h.histogram().is_empty()).then_some(h)
}

/// The side-by-side table `finstack bench` prints.
pub fn bench_table(r: &BenchReport) -> String {
    let us = |v: u64| v as f64 / 1000.0;
    let mut s = format!(
        "finstack bench: {} at {} Hz, {} pair(s) × {:.0} s per phase, load {} ({}), deadline {:.3} ms\nhost: {}\n",
        r.config,
        r.rate_hz,
        r.pairs,
        r.phase_duration_s,
        r.tools.load,
        r.tools.stress_ng,
        r.deadline_ns as f64 / 1e6,
        r.host.one_line()
    );
    s += &format!(
        "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>8}   (µs)\n",
        "measure", "count", "p50", "p99", "p99.9", "p99.99", "max", "miss/M"
    );
    for (measure, kinds) in &r.table {
        for (kind, f) in kinds {
            let l = f.latency;
            s += &format!(
                "{:<22} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.1} {:>8.1}\n",
                format!("{measure} ({kind})"),
                l.count,
                us(l.p50),
                us(l.p99),
                us(l.p999),
                us(l.p9999),
                us(l.max),
                f.misses_per_million
            );
        }
    }
    for p in &r.ratios {
        s += &format!(
            "pair {}: stack/baseline wake p50 {:.2}, p99 {:.2}, p99.9 {:.2}\n",
            p.pair, p.wake_p50, p.wake_p99, p.wake_p999
        );
    }
    for ph in r.phases.iter().filter(|p| !p.miss_events.is_empty() || p.skipped_periods > 0) {
        let ks: Vec<String> =
            ph.miss_events.iter().take(10).map(|o| format!("k={} ({:.1} ms)", o.k, o.value_ns as f64 / 1e6)).collect();
        s += &format!(
            "pair {} {}: {} late cycles, {} skipped periods: {}\n",
            ph.pair,
            ph.kind,
            ph.miss_events.len(),
            ph.skipped_periods,
            ks.join(", ")
        );
    }
    if !r.ipc.is_empty() {
        s += "IPC hop (one way, command sample):\n";
        for h in &r.ipc {
            let l = h.latency_ns;
            s += &format!(
                "  {:<15} n={:<6} p50 {:>8.2} µs  p99 {:>8.2} µs  max {:>9.2} µs\n",
                h.transport,
                l.count,
                us(l.p50),
                us(l.p99),
                us(l.max)
            );
        }
    }
    s
}
