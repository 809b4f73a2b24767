//! `finstack tune --config FILE`: the controller's gains searched on the config's plant
//! ([`finstack_ident::tune`], the in-process sim on both cores; no process is started),
//! written as a config with the tuned `[controller]`, `tune.json`, a figure of the tracking
//! before and after, and the `finstack set` line that applies the gains to a running stack.
//!
//! The robust set of plants around the config's comes from the fit's standard errors: the
//! `fit.json` beside the config (as `finstack fit` writes them together), or `--fit FILE`.
//! Without one, only the lag and the delay are varied.

use std::path::{Path, PathBuf};

use finstack_config::{Config, ConfigError};
use finstack_ident::fit::FitReport;
use finstack_ident::tune::{tune, Objective, PlantSpread, TuneError, TuneOptions, TuneProgress, TuneReport};
use finstack_model::params::AdrcGains;
use finstack_model::sim::simulate;
use finstack_view::plot::{time_series_plot, Panel, PlotError, Series, TimeSeriesPlot};

/// What `finstack tune` is asked.
#[derive(Debug, Clone)]
pub struct TuneRequest {
    /// The config whose reference, loop and plant the gains are tuned on.
    pub config: PathBuf,
    /// A config whose `[plant]` replaces `config`'s: the twin `finstack fit` wrote, tuned on
    /// the reference the lab runs rather than on the identification sweep.
    pub plant: Option<PathBuf>,
    /// The tuned config (default: `<config stem>-tuned.toml` beside it).
    pub out: Option<PathBuf>,
    /// What is minimised.
    pub objective: Objective,
    /// The search's budget (default: the tuner's).
    pub budget: Option<usize>,
    /// The fin whose reference and plant are used (default: the config's `[fin] id`).
    pub fin: Option<u32>,
    /// The fit whose standard errors spread the robust set (default: `fit.json` beside the
    /// plant's config, when there is one).
    pub fit_json: Option<PathBuf>,
}

/// Why `finstack tune` wrote nothing.
#[derive(Debug, thiserror::Error)]
pub enum TuneRunError {
    /// The config is broken.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The fit file named (or found beside the config) cannot be read.
    #[error("cannot read the fit's standard errors from {path}: {detail}")]
    Fit {
        /// The file.
        path: PathBuf,
        /// Why.
        detail: String,
    },
    /// The search failed.
    #[error(transparent)]
    Tune(#[from] TuneError),
    /// An output could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The figure could not be drawn.
    #[error(transparent)]
    Figure(#[from] PlotError),
}

/// What `finstack tune` wrote.
#[derive(Debug)]
pub struct TuneOutcome {
    /// The search's report.
    pub report: TuneReport,
    /// The fin tuned for.
    pub fin: u32,
    /// The tuned config.
    pub config: PathBuf,
    /// `tune.json`.
    pub json: PathBuf,
    /// The figure (SVG, PNG).
    pub figures: Vec<PathBuf>,
    /// The fit file whose standard errors spread the robust set, if any.
    pub spread_from: Option<PathBuf>,
    /// The `finstack set` line that applies the tuned gains to a running stack.
    pub set_line: String,
}

/// The robust set's spread from a `finstack fit` `fit.json`: the fit's standard errors, their
/// correlations and the map's band ([`PlantSpread::from_fit`]).
fn spread_from_fit(path: &Path) -> Result<PlantSpread, TuneRunError> {
    let err = |detail: String| TuneRunError::Fit { path: path.to_path_buf(), detail };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let mut v: serde_json::Value = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
    let report: FitReport = serde_json::from_value(v["fit"].take())
        .map_err(|e| err(format!("its \"fit\" is not a `finstack fit` report: {e}")))?;
    Ok(PlantSpread::from_fit(&report))
}

/// `finstack tune`: searches, then writes the tuned config, `tune.json` and the figure.
pub fn tune_config(req: &TuneRequest, progress: impl FnMut(&TuneProgress)) -> Result<TuneOutcome, TuneRunError> {
    let mut cfg = Config::load(Some(&req.config))?;
    if let Some(plant) = &req.plant {
        cfg.plant = Config::load(Some(plant))?.plant;
    }
    let fin = req.fin.unwrap_or(cfg.fin.id);
    let beside = req.plant.as_ref().unwrap_or(&req.config).with_file_name("fit.json");
    let spread_from = req.fit_json.clone().or_else(|| beside.is_file().then_some(beside));
    let spread = match &spread_from {
        Some(path) => spread_from_fit(path)?,
        None => PlantSpread::default(),
    };
    let defaults = TuneOptions::default();
    let opts =
        TuneOptions { objective: req.objective, budget: req.budget.unwrap_or(defaults.budget), spread, ..defaults };
    let setup = cfg.sim_setup(fin);
    let report = tune(&setup, &opts, progress)?;
    let out = req.out.clone().unwrap_or_else(|| {
        let stem = req.config.file_stem().map_or_else(|| "config".into(), |s| s.to_string_lossy().into_owned());
        req.config.with_file_name(format!("{stem}-tuned.toml"))
    });
    let dir = out.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let write = |path: &Path, text: &str| {
        std::fs::create_dir_all(&dir)
            .and_then(|()| std::fs::write(path, text))
            .map_err(|source| TuneRunError::Write { path: path.to_path_buf(), source })
    };
    let after = report.after.gains.to_gains(&cfg.controller.gains());
    let mut tuned = cfg.clone();
    tuned.controller.set_gains(&after);
    let set_line = set_line(fin, &after);
    write(
        &out,
        &format!(
            "# Tuned by `finstack tune` on the plant of {} ({} objective, worst over {} plants):\n\
             # worst {:.3} mm with the config's gains, {:.3} mm with these. Apply them to a running stack:\n\
             #   {set_line}\n{}",
            req.plant.as_ref().unwrap_or(&req.config).display(),
            req.objective,
            report.plants.len(),
            report.before.worst,
            report.after.worst,
            tuned.to_toml_string()
        ),
    )?;
    let json = dir.join("tune.json");
    let v = serde_json::json!({ "config": req.config, "plant": req.plant, "fin": fin, "spread_from": spread_from, "set_line": set_line, "tune": report });
    write(&json, &serde_json::to_string_pretty(&v).expect("a tune report serialises"))?;
    let figures = tracking_figure(&dir, &cfg, fin, &after)?;
    Ok(TuneOutcome { report, fin, config: out, json, figures, spread_from, set_line })
}

/// The `finstack set` line for these gains (every live gain: ξ1 and ξ2 step, k, α, δ and b0
/// ramp over `controller.ramp_s`).
pub fn set_line(fin: u32, g: &AdrcGains) -> String {
    format!(
        "finstack set --fin {fin} controller.xi1={} controller.xi2={} controller.k={} controller.alpha={} \
         controller.delta={} controller.b0={}",
        g.xi1, g.xi2, g.k, g.alpha, g.delta, g.b0
    )
}

/// `tune.svg`/`.png`: z_d, y and the tracking error on the config's own plant, with the
/// config's gains and the tuned ones.
fn tracking_figure(dir: &Path, cfg: &Config, fin: u32, tuned: &AdrcGains) -> Result<Vec<PathBuf>, TuneRunError> {
    let before_setup = cfg.sim_setup(fin);
    let after_setup = finstack_model::sim::SimSetup { gains: *tuned, ..before_setup.clone() };
    let before = simulate(&before_setup, |_, _| {});
    let after = simulate(&after_setup, |_, _| {});
    let t: Vec<f64> = before.iter().map(|r| r.t_s).collect();
    let col = |rows: &[finstack_model::cycle::TrajectoryRow], f: fn(&finstack_model::cycle::TrajectoryRow) -> f64| {
        rows.iter().map(f).collect::<Vec<f64>>()
    };
    let (z_d, y_before, y_after) = (col(&before, |r| r.z_d_mm), col(&before, |r| r.y_mm), col(&after, |r| r.y_mm));
    let (r_before, r_after) = (col(&before, |r| r.r_mm), col(&after, |r| r.r_mm));
    let plot = TimeSeriesPlot {
        title: "finstack tune: tracking on the config's plant, before and after",
        x_label: "t (s)",
        x: &t,
        panels: vec![
            Panel {
                y_label: "z (mm)",
                series: vec![
                    Series { label: "z_d", y: &z_d },
                    Series { label: "y, config's gains", y: &y_before },
                    Series { label: "y, tuned gains", y: &y_after },
                ],
                ref_lines: Vec::new(),
            },
            Panel {
                y_label: "r = z_d − y (mm)",
                series: vec![
                    Series { label: "config's gains", y: &r_before },
                    Series { label: "tuned gains", y: &r_after },
                ],
                ref_lines: Vec::new(),
            },
        ],
    };
    let (svg, png) = (dir.join("tune.svg"), dir.join("tune.png"));
    time_series_plot(&plot, &svg, &png)?;
    Ok(vec![svg, png])
}
