//! `finstack bench`: the deadline evidence. In one run, on the controller's core and policy:
//!
//! 1. a **platform baseline** per pair: the bare timer loop of [`crate::baseline`], then,
//!    when rt-tests is installed, Debian's `cyclictest` in a phase of its own as an external
//!    cross-check (side by side on one core and priority, each would perturb the other);
//! 2. the **full stack** (`finstack run` with the plant in freerun mode, its sentinels
//!    attributing every miss) at `--rate`;
//! 3. baseline/stack **pairs** alternating, so that drift of the machine shows in both, with
//!    stack/baseline ratios computed pair by pair; or, with `--compare`, **A/B pairs** of two
//!    variants of the stack (with and without the sentinels; the valve driver on the I/O
//!    core or on the controller's), alternating which goes first;
//! 4. optional **load** from `stress-ng`, started and stopped by the bench;
//! 5. the **IPC hop** comparison of [`crate::ipc_bench`], and its busy-polling ping-pong.
//!
//! Stack phases last `--duration` seconds, baseline and cyclictest phases
//! `--baseline-duration` (default: the same). Outputs: one `.hgrm` per measure and phase,
//! merged `.hgrm` per measure, `bench.json` with the side-by-side table and the headline —
//! the stack's own misses per million cycles — and the percentile plot.

mod cyclictest;
mod fins;
mod load;
mod phases;
mod plot;
mod recording;
mod schema;
mod table;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub use cyclictest::read_cyclictest_json;
pub use load::Load;
pub use schema::{BenchReport, GrowthRow, Headline, MeasureFigures, PairRatios, Phase, Tools, DEADLINE_MEASURES};
pub use table::bench_table;

use crate::ipc_bench::{HopResult, PingPongResult};
use crate::progress::Progress;
use finstack_config::{Config, PlantMode};
use finstack_rt::latency::{write_hgrm_files, LatencyHistogram};
use finstack_rt::platform::HostInfo;
use finstack_rt::{termination_requested, RtRequest};
use load::LoadGenerator;
use phases::{baseline_phase, cyclictest_phase, stack_phase, Results};

/// The A/B comparisons `finstack bench --compare` runs instead of baseline/stack pairs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Compare {
    /// The stack with its sentinels (`stack`) and without (`stack-no-sentinel`): what the
    /// witness costs the stack.
    Sentinel,
    /// The valve driver on the I/O core (`stack-valve-io-core`) and on the controller's core
    /// below the controller's priority (`stack-valve-same-core`): a same-core wake needs no
    /// cross-core interrupt.
    ValvePlacement,
    /// The stack without the kernel trace (`stack`) and with it (`stack-traced`, `fin-tracer`):
    /// what tracing the stack's cores costs it.
    Trace,
    /// The launcher pinned to the I/O core (`stack`, the default) and left on every core
    /// (`stack-launcher-unpinned`): what keeping the stack's own non-RT work off the
    /// controller's core is worth.
    Pinning,
    /// The sentinels' releases half a period off the controller's (`stack`, the default) and
    /// on them (`stack-sentinel-aligned`): what one interrupt waking both costs the controller.
    SentinelOffset,
}

impl Compare {
    /// The kebab-case name.
    pub fn name(self) -> &'static str {
        match self {
            Compare::Sentinel => "sentinel",
            Compare::ValvePlacement => "valve-placement",
            Compare::Trace => "trace",
            Compare::Pinning => "pinning",
            Compare::SentinelOffset => "sentinel-offset",
        }
    }

    /// The two variants compared, A then B.
    fn variants(self) -> [StackVariant; 2] {
        match self {
            Compare::Sentinel => [
                StackVariant::named("stack"),
                StackVariant { sentinel: false, ..StackVariant::named("stack-no-sentinel") },
            ],
            Compare::ValvePlacement => [
                StackVariant::named("stack-valve-io-core"),
                StackVariant { valve_on_controller_core: true, ..StackVariant::named("stack-valve-same-core") },
            ],
            Compare::Trace => [
                StackVariant::named("stack"),
                StackVariant { trace: Some(true), ..StackVariant::named("stack-traced") },
            ],
            Compare::Pinning => [
                StackVariant::named("stack"),
                StackVariant { launcher_unpinned: true, ..StackVariant::named("stack-launcher-unpinned") },
            ],
            Compare::SentinelOffset => [
                StackVariant::named("stack"),
                StackVariant { sentinel_aligned: true, ..StackVariant::named("stack-sentinel-aligned") },
            ],
        }
    }
}

/// How one stack phase sets up the stack.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct StackVariant {
    /// The phase kind in `bench.json` and its directory name.
    pub kind: String,
    /// Run the sentinels.
    pub sentinel: bool,
    /// Put the valve driver on the controller's core.
    pub valve_on_controller_core: bool,
    /// Fins driven (`[fins] count`).
    pub fins: u32,
    /// One process set per fin instead of one controller for all.
    pub per_fin_processes: bool,
    /// `[trace] enabled` for this phase (`None`: the config's).
    pub trace: Option<bool>,
    /// Leave the launcher unpinned (`RunOptions::launcher_unpinned`).
    pub launcher_unpinned: bool,
    /// The sentinels' releases on the controller's (`[sentinel] offset = false`).
    pub sentinel_aligned: bool,
}

impl StackVariant {
    /// The bench's default stack phase, of the config's fins.
    pub(super) fn named(kind: &str) -> StackVariant {
        StackVariant {
            kind: kind.to_string(),
            sentinel: true,
            valve_on_controller_core: false,
            fins: 0,
            per_fin_processes: false,
            trace: None,
            launcher_unpinned: false,
            sentinel_aligned: false,
        }
    }

    fn apply(&self, cfg: &mut Config) {
        cfg.sentinel.enabled = self.sentinel;
        if self.valve_on_controller_core {
            cfg.rt.valve_core = Some(cfg.rt.controller_core);
        }
        if self.fins > 0 {
            cfg.fins.count = self.fins;
        }
        if let Some(trace) = self.trace {
            cfg.trace.enabled = trace;
        }
        if self.sentinel_aligned {
            cfg.sentinel.offset = false;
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
    /// Length of each baseline and cyclictest phase, s (`None`: `duration_s`).
    pub baseline_duration: Option<f64>,
    /// Run A/B pairs of two stack variants instead of baseline/stack pairs.
    pub compare: Option<Compare>,
    /// Samples per transport in the IPC comparison, and timed round trips per placement in
    /// the ping-pong (0 skips both).
    pub ipc_samples: u64,
    /// Send rate of the IPC comparison, Hz.
    pub ipc_rate_hz: f64,
    /// The `finstack` executable (the binaries of the stack are beside it).
    pub finstack_exe: PathBuf,
    /// Show progress.
    pub progress: bool,
    /// Instead of one stack phase per pair, each of these fin counts in both layouts (one
    /// controller for all fins, a process set per fin): the cost growth.
    pub fins: Vec<u32>,
}

impl BenchOptions {
    /// Length of each baseline and cyclictest phase, s.
    pub fn baseline_duration_s(&self) -> f64 {
        self.baseline_duration.unwrap_or(self.duration_s)
    }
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
        source: crate::launcher::RunError,
    },
    /// The baseline could not get its scheduling (with `require_rt`).
    #[error("baseline: {0}")]
    Baseline(#[from] finstack_rt::RtSetupError),
    /// The IPC comparison failed.
    #[error(transparent)]
    Ipc(#[from] crate::ipc_bench::IpcBenchError),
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

/// The settings every phase of one bench shares.
struct Bench<'a> {
    /// The config as the bench runs it: its rate and phase length, the plant in freerun.
    cfg: Config,
    opts: &'a BenchOptions,
    /// The controller's scheduling, which the baseline measures with.
    request: RtRequest,
    period_ns: u64,
    deadline_ns: u64,
    /// Releases per baseline phase.
    baseline_cycles: u64,
}

impl<'a> Bench<'a> {
    fn new(cfg: &Config, opts: &'a BenchOptions) -> Self {
        let mut cfg = cfg.clone();
        cfg.loop_.period_s = 1.0 / opts.rate_hz;
        cfg.loop_.deadline_s = cfg.loop_.deadline_s.filter(|d| *d <= cfg.loop_.period_s);
        cfg.loop_.duration_s = opts.duration_s;
        cfg.plant.mode = PlantMode::Freerun;
        cfg.plant.rate_hz = opts.rate_hz;
        let request = finstack_stack::process::Role::Controller.rt_request(&cfg);
        let (period_ns, deadline_ns) = (cfg.loop_.period_ns(), cfg.loop_.deadline_ns());
        let baseline_cycles = (opts.baseline_duration_s() * opts.rate_hz).round().max(1.0) as u64;
        Self { cfg, opts, request, period_ns, deadline_ns, baseline_cycles }
    }

    /// About how long the whole bench takes: the phases of each pair, a few seconds of start
    /// and stop per stack phase, the IPC comparison (which sends at a quarter of the pace it
    /// could) and the ping-pong.
    fn expected_s(&self) -> f64 {
        let (opts, pairs) = (self.opts, f64::from(self.opts.pairs));
        let ipc_s = opts.ipc_samples as f64 / opts.ipc_rate_hz * 4.0
            + 2.0
            + crate::ipc_bench::ping_pong_expected_s(opts.ipc_samples);
        let pair_s = if !opts.fins.is_empty() {
            let platform = if cyclictest::available() { 2.0 } else { 1.0 };
            2.0 * opts.fins.len() as f64 * (opts.duration_s + 4.0) + platform * opts.baseline_duration_s()
        } else if opts.compare.is_some() {
            2.0 * (opts.duration_s + 3.0)
        } else {
            let platform = if cyclictest::available() { 2.0 } else { 1.0 };
            opts.duration_s + 3.0 + platform * opts.baseline_duration_s()
        };
        pair_s * pairs + ipc_s
    }
}

fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?.to_str()?.split(':').map(|d| Path::new(d).join(name)).find(|p| p.is_file())
}

/// Runs the bench and writes `opts.out`.
pub fn run_bench(cfg: &Config, opts: &BenchOptions) -> Result<BenchReport, BenchError> {
    let wall = Instant::now();
    std::fs::create_dir_all(&opts.out).map_err(|e| out_err(&opts.out, e))?;
    let b = Bench::new(cfg, opts);
    let config_path = opts.out.join("config.toml");
    std::fs::write(&config_path, b.cfg.to_toml_string()).map_err(|e| out_err(&config_path, e))?;
    let total_s = b.expected_s();
    let mut progress = Progress::for_bench(opts.progress, Duration::from_secs_f64(total_s));
    let (load, stress_ng) = LoadGenerator::start(opts.load, total_s.ceil() as u64 + 30);
    let cyclictest_available = cyclictest::available();
    if load.is_some() {
        std::thread::sleep(Duration::from_secs(1)); // let the load ramp up
    }
    let mut results = Results::default();
    for pair in 1..=opts.pairs {
        if termination_requested() {
            return Err(BenchError::Interrupted);
        }
        if let Some(compare) = opts.compare {
            // A then B in odd pairs, B then A in even ones: neither always goes first.
            let mut variants = compare.variants();
            if pair % 2 == 0 {
                variants.reverse();
            }
            for v in &variants {
                progress.phase(&format!("pair {pair}/{}: {} at {} Hz", opts.pairs, v.kind, opts.rate_hz));
                stack_phase(&b, pair, v, None, &mut results)?;
            }
            continue;
        }
        if !opts.fins.is_empty() {
            progress.phase(&format!("pair {pair}/{}: platform baseline", opts.pairs));
            baseline_phase(&b, pair, &mut results)?;
            if cyclictest_available {
                progress.phase(&format!("pair {pair}/{}: cyclictest", opts.pairs));
                cyclictest_phase(&b, pair, &mut results)?;
            }
            for &n in &opts.fins {
                for v in fins::variants(n, pair) {
                    progress.phase(&format!("pair {pair}/{}: {} at {} Hz", opts.pairs, v.kind, opts.rate_hz));
                    stack_phase(&b, pair, &v, None, &mut results)?;
                }
            }
            continue;
        }
        progress.phase(&format!("pair {pair}/{}: platform baseline", opts.pairs));
        let baseline_wake = baseline_phase(&b, pair, &mut results)?;
        if cyclictest_available {
            progress.phase(&format!("pair {pair}/{}: cyclictest", opts.pairs));
            cyclictest_phase(&b, pair, &mut results)?;
        }
        progress.phase(&format!("pair {pair}/{}: full stack at {} Hz", opts.pairs, opts.rate_hz));
        stack_phase(&b, pair, &StackVariant::named("stack"), Some(&baseline_wake), &mut results)?;
    }
    let ipc = ipc_phase(&b, &config_path, &mut progress)?;
    let ipc_ping_pong = ping_pong_phase(&b, &config_path, &mut progress)?;
    drop(load);
    if let Err(e) = finstack_wire::ipc::clean_up_domain(&b.cfg.ipc.prefix) {
        eprintln!("finstack bench: warning: iceoryx2 clean-up of prefix {:?}: {e}", b.cfg.ipc.prefix);
    }
    progress.finish();
    let mut table = write_merged(&opts.out, &results.merged, b.deadline_ns)?;
    for ((kind, measure), by) in &results.by_cause {
        if let Some(f) = table.get_mut(measure).and_then(|kinds| kinds.get_mut(kind)) {
            *f = f.with_causes(*by);
        }
    }
    let headline = headline(&results, &table);
    let fins_growth = fins::growth_rows(&opts.fins, &results.merged, &results.by_cause, &results.growth);
    let report = BenchReport {
        config: b.cfg.name.clone(),
        rate_hz: opts.rate_hz,
        period_ns: b.period_ns,
        deadline_ns: b.deadline_ns,
        phase_duration_s: opts.duration_s,
        pairs: opts.pairs,
        tools: Tools { load: opts.load, stress_ng, cyclictest_available },
        host: HostInfo::current(),
        scheduling: results.scheduling,
        phases: results.phases,
        table,
        ratios: results.ratios,
        headline,
        compare: opts.compare.map(|c| c.name().to_string()),
        baseline_duration_s: if opts.compare.is_some() { 0.0 } else { opts.baseline_duration_s() },
        ipc,
        ipc_ping_pong,
        wall_time_s: wall.elapsed().as_secs_f64(),
        fins_growth,
    };
    finstack_stack::process::write_report(&opts.out, "bench.json", &report).map_err(|e| out_err(&opts.out, e))?;
    plot::write_percentile_plot(&opts.out, &report)?;
    fins::write_growth_plot(&opts.out, &report)?;
    Ok(report)
}

/// The unexplained misses, the stack's own and the platform's over every stack phase (of
/// kind `stack`, or both variants of a `--compare`), beside the bare timer loop's.
fn headline(results: &Results, table: &BTreeMap<String, BTreeMap<String, MeasureFigures>>) -> Option<Headline> {
    if results.stack_cycles == 0 {
        return None;
    }
    let mut by = finstack_data::attribution::ByCause::default();
    for c in results.by_cause.values() {
        by.merge(c);
    }
    let per_million = |n: u64| n as f64 * 1e6 / results.stack_cycles as f64;
    Some(Headline {
        cycles: results.stack_cycles,
        unexplained_misses: by.unexplained,
        unexplained_misses_per_million: per_million(by.unexplained),
        stack_misses: by.stack,
        stack_misses_per_million: per_million(by.stack),
        platform_misses: by.platform,
        platform_misses_per_million: per_million(by.platform),
        stack_skips: results.stack_skips,
        baseline_misses_per_million: table
            .get("wake")
            .and_then(|k| k.get("baseline"))
            .map_or(0.0, |f| f.misses_per_million),
    })
}

/// The IPC hop comparison, unless `--ipc-samples 0`.
fn ipc_phase(b: &Bench, config_path: &Path, progress: &mut Progress) -> Result<Vec<HopResult>, BenchError> {
    let opts = b.opts;
    if opts.ipc_samples == 0 {
        return Ok(Vec::new());
    }
    progress.phase("IPC hop comparison");
    let out = opts.out.join("ipc");
    Ok(crate::ipc_bench::compare(&b.cfg, config_path, &opts.finstack_exe, opts.ipc_samples, opts.ipc_rate_hz, &out)?)
}

/// The IPC ping-pong of [`crate::ipc_bench::ping_pong`], unless `--ipc-samples 0`.
fn ping_pong_phase(b: &Bench, config_path: &Path, progress: &mut Progress) -> Result<Vec<PingPongResult>, BenchError> {
    let opts = b.opts;
    if opts.ipc_samples == 0 {
        return Ok(Vec::new());
    }
    progress.phase("IPC ping-pong (same core, cross core)");
    let out = opts.out.join("ipc");
    Ok(crate::ipc_bench::ping_pong(&b.cfg, config_path, &opts.finstack_exe, opts.ipc_samples, &out)?)
}

/// Writes one `<measure>-<kind>.hgrm` per merged histogram into `dir`; returns the figures as
/// `bench.json`'s table: measure → kind → figures.
fn write_merged(
    dir: &Path,
    merged: &BTreeMap<(String, String), LatencyHistogram>,
    deadline_ns: u64,
) -> Result<BTreeMap<String, BTreeMap<String, MeasureFigures>>, BenchError> {
    let mut table: BTreeMap<String, BTreeMap<String, MeasureFigures>> = BTreeMap::new();
    for ((measure, kind), h) in merged {
        // cyclictest's figures count misses whatever the measure it stands beside
        let m = if kind == "cyclictest" { "cyclictest" } else { measure.as_str() };
        table.entry(measure.clone()).or_default().insert(kind.clone(), MeasureFigures::of(h, deadline_ns, m));
    }
    let names: Vec<String> = merged.keys().map(|(measure, kind)| format!("{measure}-{kind}")).collect();
    let named: Vec<(&str, LatencyHistogram)> = names.iter().map(String::as_str).zip(merged.values().cloned()).collect();
    write_hgrm_files(dir, &named).map_err(|e| out_err(dir, e))?;
    Ok(table)
}
