//! `finstack fit RUN_DIR`: the fin identified from what a run recorded
//! ([`finstack_ident::fit`]), written as a config whose `[plant]` is that fin's twin.
//!
//! The data is the fin's own recording: the voltages its valve driver applied (valve samples)
//! and the positions its state source measured (state samples). Which source is the fin: the
//! hardware driver's states when the run had one (`--plant hardware` or `both`), else the
//! plant emulator's. Each measurement is timed by the release that uses it, because that is
//! what the twin must reproduce: the emulator publishes at t_k the output at t_k − `delay_s`,
//! so the fitted dead time holds the device's own delay, the hardware driver's read lead and
//! the I/O module's latency together.
//! - A lockstep emulator is timed on its model clock: command k is applied over
//!   [t_k, t_{k+1}] and state k is y at t_k, exactly; its stall commands are not steps.
//! - Anything else runs on the wall clock: a valve sample applies from its `applied_ns`, and a
//!   state serves the first release at or after its `sample_time_ns` (a hardware read leaves
//!   a lead before the release it serves; a freerun emulator's newest tick is taken at the
//!   next release). The run clock's t_0 comes from the valve samples' release times.

use std::path::{Path, PathBuf};

use finstack_config::{Config, ConfigError, PlantMode};
use finstack_data::recording::for_each_recorded;
use finstack_data::summary::RunSummary;
use finstack_ident::fit::{effective_inputs, fit, FitError, FitInput, FitOptions, FitReport};
use finstack_view::plot::{time_series_plot, timeline_plot, Panel, PlotError, Series, TimeSeriesPlot};
use finstack_view::plot::{TimelineMarks, TimelinePlot, TimelineSeries};
use finstack_wire::samples::{command_flags, valve_flags};

/// What `finstack fit` is asked.
#[derive(Debug, Clone)]
pub struct FitRequest {
    /// The run directory.
    pub run_dir: PathBuf,
    /// The fin (default: the run's `[fin] id`).
    pub fin: Option<u32>,
    /// The fitted config (default: `RUN_DIR/fit/fitted.toml`, `fit/fin-<id>/` for a
    /// multi-fin run).
    pub out: Option<PathBuf>,
    /// The share of the measurements held out for validation, from the end.
    pub holdout: f64,
}

/// Why `finstack fit` wrote nothing.
#[derive(Debug, thiserror::Error)]
pub enum FitRunError {
    /// The run directory's `config.toml` is missing or broken.
    #[error("{dir} has no usable config.toml: {source}")]
    Config {
        /// The run directory.
        dir: PathBuf,
        /// Why.
        source: ConfigError,
    },
    /// The fin is not one of the run's.
    #[error("fin {fin} is not in this run (its fins: {fins:?})")]
    NoSuchFin {
        /// The fin asked for.
        fin: u32,
        /// The run's fins.
        fins: Vec<u32>,
    },
    /// The data cannot identify the model, or the fit failed: nothing was written.
    #[error("{0}")]
    Refused(#[from] FitError),
    /// An output could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A figure could not be drawn.
    #[error("{0}")]
    Figure(#[from] PlotError),
}

/// Where the states came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FittedSource {
    /// The plant emulator (its `source_id`).
    Emulator,
    /// The hardware driver (its `source_id`).
    Hardware,
}

/// The recording of one fin, ready to fit, with what was left out and why.
#[derive(Debug, Clone)]
pub struct FitData {
    /// The series the fit is given.
    pub input: FitInput,
    /// Whose states these are.
    pub source: FittedSource,
    /// That source's `source_id`.
    pub source_id: u32,
    /// Timed on the model clock (a lockstep emulator) rather than the wall clock.
    pub model_clock: bool,
    /// Valve samples left out: a lockstep stall's stand-in (the emulator did not step on it).
    pub stall_valve_samples: u64,
    /// State samples of other sources (the other half of `--plant both`).
    pub other_source_states: u64,
    /// State samples after the last release (nothing used them).
    pub unused_states: u64,
}

/// What `finstack fit` wrote.
#[derive(Debug)]
pub struct FitOutcome {
    /// The run directory.
    pub run_dir: PathBuf,
    /// The fin fitted.
    pub fin: u32,
    /// The data fitted.
    pub data: FitData,
    /// The fit.
    pub report: FitReport,
    /// The fitted config.
    pub config: PathBuf,
    /// `fit.json`, the figures beside it.
    pub json: PathBuf,
    /// The figures written (SVG and PNG of each).
    pub figures: Vec<PathBuf>,
}

/// Reads fin `fin`'s recording from `run_dir` into the fit's series.
pub fn load_fit_data(run_dir: &Path, cfg: &Config, summary: Option<&RunSummary>, fin: u32) -> FitData {
    let hardware = summary.and_then(|s| s.hardware.as_ref()).map(|h| h.source_id);
    let (source, source_id) = match hardware {
        Some(id) => (FittedSource::Hardware, id),
        None => (FittedSource::Emulator, cfg.plant.source_id),
    };
    let model_clock = source == FittedSource::Emulator && cfg.plant.mode == PlantMode::Lockstep;
    let period_ns = cfg.loop_.period_s * 1e9;
    let mut valves = Vec::new();
    let mut states = Vec::new();
    let (mut cycles, mut held) = (0u64, 0u64);
    let mut other_source_states = 0;
    let keep = |topic: &str| {
        topic.starts_with(&format!("/fin/{fin}/")) && ["valve", "state", "telemetry"].iter().any(|t| topic.ends_with(t))
    };
    for_each_recorded(run_dir, keep, |m| match m.topic.as_str() {
        "valve" => valves.push(m.value),
        "state" if m.u64("source_id") == u64::from(source_id) => states.push(m.value),
        "state" => other_source_states += 1,
        "telemetry" => {
            cycles += 1;
            held += u64::from(m.u64("flags") & u64::from(command_flags::HOLD) != 0);
        }
        _ => {}
    });
    let f = |v: &serde_json::Value, k: &str| v.get(k).and_then(serde_json::Value::as_f64).unwrap_or(f64::NAN);
    let flags = |v: &serde_json::Value| k_u64(v, "flags");
    let stall = u64::from(valve_flags::LOCKSTEP_STALL);
    let stall_valve_samples = valves.iter().filter(|v| flags(v) & stall != 0).count() as u64;
    let Timed { mut applied, measured, unused: unused_states } = if model_clock {
        let from_command = u64::from(valve_flags::FROM_COMMAND);
        let applied = valves
            .iter()
            .filter(|v| flags(v) & from_command != 0 && flags(v) & stall == 0)
            .map(|v| (k_u64(v, "command_k") as f64 * cfg.loop_.period_s, f(v, "lower_v") - f(v, "upper_v")))
            .collect::<Vec<_>>();
        let measured = states.iter().map(|s| (f(s, "t_s"), f(s, "y_mm"))).collect::<Vec<_>>();
        Timed { applied, measured, unused: 0 }
    } else {
        wall_clock_series(&valves, &states, period_ns)
    };
    let mut measured: Vec<(f64, f64)> = measured.into_iter().filter(|(t, y)| t.is_finite() && y.is_finite()).collect();
    applied.sort_by(|a, b| a.0.total_cmp(&b.0));
    measured.sort_by(|a, b| a.0.total_cmp(&b.0));
    let input = FitInput {
        applied,
        measured,
        s_mm: cfg.plant.s_mm,
        l_mm: cfg.plant.l_mm,
        period_s: cfg.loop_.period_s,
        u_max_v: cfg.valve.max_v,
        cycles,
        held_cycles: held,
    };
    FitData { input, source, source_id, model_clock, stall_valve_samples, other_source_states, unused_states }
}

fn k_u64(v: &serde_json::Value, key: &str) -> u64 {
    v.get(key).and_then(serde_json::Value::as_u64).unwrap_or(0)
}

/// The applied and measured series on one clock, and the states no release used.
struct Timed {
    applied: Vec<(f64, f64)>,
    measured: Vec<(f64, f64)>,
    unused: u64,
}

/// The wall-clock series: t_0 from the first valve sample's release (`release_ns` − k·h), a
/// valve sample from its `applied_ns`, a state at the first release at or after its
/// `sample_time_ns`.
fn wall_clock_series(valves: &[serde_json::Value], states: &[serde_json::Value], period_ns: f64) -> Timed {
    let f = |v: &serde_json::Value, k: &str| v.get(k).and_then(serde_json::Value::as_f64).unwrap_or(f64::NAN);
    let Some(first) = valves.iter().find(|v| k_u64(v, "release_ns") > 0) else {
        return Timed { applied: Vec::new(), measured: Vec::new(), unused: states.len() as u64 };
    };
    let t0_ns = k_u64(first, "release_ns") as f64 - k_u64(first, "command_k") as f64 * period_ns;
    let run_s = |ns: u64| (ns as f64 - t0_ns) / 1e9;
    let applied = valves.iter().map(|v| (run_s(k_u64(v, "applied_ns")), f(v, "lower_v") - f(v, "upper_v"))).collect();
    let mut releases: Vec<u64> = valves.iter().map(|v| k_u64(v, "release_ns")).filter(|&r| r > 0).collect();
    releases.sort_unstable();
    releases.dedup();
    let mut measured = Vec::with_capacity(states.len());
    let mut unused = 0;
    for s in states {
        let at = k_u64(s, "sample_time_ns");
        match releases.get(releases.partition_point(|&r| r < at)) {
            Some(&release) => measured.push((run_s(release), f(s, "y_mm"))),
            None => unused += 1,
        }
    }
    Timed { applied, measured, unused }
}

/// The directory a fit of fin `fin` writes to by default.
pub fn default_fit_dir(run_dir: &Path, cfg: &Config, fin: u32) -> PathBuf {
    if cfg.is_multi_fin() {
        run_dir.join("fit").join(format!("fin-{fin}"))
    } else {
        run_dir.join("fit")
    }
}

/// `finstack fit`: loads the run, fits, and writes the fitted config, `fit.json` and the
/// figures. Nothing is written when the data cannot identify the model.
pub fn fit_run(req: &FitRequest, progress: impl FnMut(&str)) -> Result<FitOutcome, FitRunError> {
    let cfg = Config::load(Some(&req.run_dir.join("config.toml")))
        .map_err(|source| FitRunError::Config { dir: req.run_dir.clone(), source })?;
    let fin = req.fin.unwrap_or(cfg.fin.id);
    if !cfg.fin_ids().contains(&fin) {
        return Err(FitRunError::NoSuchFin { fin, fins: cfg.fin_ids() });
    }
    let summary = RunSummary::read(&req.run_dir.join("summary.json")).ok();
    let data = load_fit_data(&req.run_dir, &cfg, summary.as_ref(), fin);
    let opts = FitOptions { holdout_fraction: req.holdout, ..FitOptions::default() };
    let report = fit(&data.input, &opts, progress)?;
    let config = req.out.clone().unwrap_or_else(|| default_fit_dir(&req.run_dir, &cfg, fin).join("fitted.toml"));
    let dir = config.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let write = |path: &Path, text: &str| {
        std::fs::create_dir_all(&dir)
            .and_then(|()| std::fs::write(path, text))
            .map_err(|source| FitRunError::Write { path: path.to_path_buf(), source })
    };
    let mut fitted = cfg.clone();
    let mut plant = report.plant.apply_to(&cfg.plant.params());
    plant.delay_s = report.plant.delay_for_period_s(emulator_step_s(&cfg));
    fitted.plant = cfg.plant.with_params(&plant);
    write(&config, &fitted_toml(&req.run_dir, fin, &fitted, &report))?;
    let json = dir.join("fit.json");
    write(&json, &fit_json(&req.run_dir, fin, &data, &report))?;
    let figures = fit_figures(&dir, &data.input, &report)?;
    Ok(FitOutcome { run_dir: req.run_dir.clone(), fin, data, report, config, json, figures })
}

/// The step of the twin's emulator: the loop's period in lockstep, 1/`rate_hz` in freerun. The
/// emulator holds its measurement a whole number of its steps, so the fitted config's
/// `delay_s` is the fitted dead time rounded to the nearest step (fit.json keeps the fitted
/// value).
fn emulator_step_s(cfg: &Config) -> f64 {
    match cfg.plant.mode {
        PlantMode::Lockstep => cfg.loop_.period_s,
        PlantMode::Freerun => 1.0 / cfg.plant.rate_hz,
    }
}

/// The fitted config: the run's own, its `[plant]` the fit's, with a header that says so.
fn fitted_toml(run_dir: &Path, fin: u32, cfg: &Config, r: &FitReport) -> String {
    format!(
        "# Fitted by `finstack fit` from fin {fin} of {}: [plant] is that fin's twin (fit.json beside\n\
         # this file has each value's standard error). Prediction rms {:.3} mm on the fitted part,\n\
         # {:.3} mm on the held-out tail.\n{}",
        run_dir.display(),
        r.rms_fit_mm,
        r.rms_holdout_mm,
        cfg.to_toml_string()
    )
}

/// `fit.json`: the run, the data used and left out, and the fit's report.
fn fit_json(run_dir: &Path, fin: u32, data: &FitData, r: &FitReport) -> String {
    let v = serde_json::json!({
        "run_dir": run_dir,
        "fin": fin,
        "data": {
            "source": data.source,
            "source_id": data.source_id,
            "clock": if data.model_clock { "model" } else { "wall" },
            "applied_samples": data.input.applied.len(),
            "measured_samples": data.input.measured.len(),
            "cycles": data.input.cycles,
            "held_cycles": data.input.held_cycles,
            "left_out": {
                "lockstep_stall_valve_samples": data.stall_valve_samples,
                "other_source_states": data.other_source_states,
                "states_after_the_last_release": data.unused_states,
            },
        },
        "fit": r,
    });
    serde_json::to_string_pretty(&v).expect("a fit report serialises")
}

/// The measurements on the static map: (u_eff(t − d), y) with the fitted lag and delay, at
/// most [`MAP_POINTS`] of them, evenly spread over the run.
fn map_data(input: &FitInput, r: &FitReport) -> Vec<(f64, f64)> {
    let every = input.measured.len().div_ceil(MAP_POINTS).max(1);
    let picked: Vec<(f64, f64)> = input.measured.iter().step_by(every).copied().collect();
    let times: Vec<f64> = picked.iter().map(|p| p.0).collect();
    effective_inputs(&r.plant, &input.applied, &times).into_iter().zip(picked).map(|(u, (_, y))| (u, y)).collect()
}

/// The most measurements drawn on the static map.
const MAP_POINTS: usize = 3000;

/// `fit.svg`/`.png` (y measured against predicted over time, the held-out tail apart) and
/// `fit-map.svg`/`.png` (the fitted static map z(u) through the data).
fn fit_figures(dir: &Path, input: &FitInput, r: &FitReport) -> Result<Vec<PathBuf>, FitRunError> {
    let mut t = Vec::new();
    let (mut measured, mut fitted, mut held_out) = (Vec::new(), Vec::new(), Vec::new());
    for &(ti, y, p) in &r.fit_prediction {
        t.push(ti);
        measured.push(y);
        fitted.push(p);
        held_out.push(f64::NAN);
    }
    for &(ti, y, p) in &r.holdout_prediction {
        t.push(ti);
        measured.push(y);
        fitted.push(f64::NAN);
        held_out.push(p);
    }
    let title =
        format!("finstack fit: prediction rms {:.3} mm fitted, {:.3} mm held out", r.rms_fit_mm, r.rms_holdout_mm);
    let plot = TimeSeriesPlot {
        title: &title,
        x_label: "t (s)",
        x: &t,
        panels: vec![Panel {
            y_label: "y (mm)",
            series: vec![
                Series { label: "measured", y: &measured },
                Series { label: "predicted (fitted part)", y: &fitted },
                Series { label: "predicted (held out)", y: &held_out },
            ],
            ref_lines: Vec::new(),
        }],
    };
    let (svg, png) = (dir.join("fit.svg"), dir.join("fit.png"));
    time_series_plot(&plot, &svg, &png)?;
    let map: Vec<(f64, f64)> = r.static_map.iter().map(|p| (p.u_v, p.z_mm)).collect();
    let data = map_data(input, r);
    let map_title = format!(
        "finstack fit: the static map z(u) over |u| {:.2}–{:.2} V",
        r.applied_u_range_v.0, r.applied_u_range_v.1
    );
    let map_plot = TimelinePlot {
        title: &map_title,
        x_label: "u_eff (V)",
        y_label: "z (mm)",
        series: vec![TimelineSeries { label: "fitted z(u)", points: &map }],
        marks: vec![TimelineMarks { label: "measured y at the fitted u_eff(t − delay)", points: &data }],
        threshold: None,
        log_y: false,
    };
    let (map_svg, map_png) = (dir.join("fit-map.svg"), dir.join("fit-map.png"));
    timeline_plot(&map_plot, &map_svg, &map_png)?;
    Ok(vec![svg, png, map_svg, map_png])
}
