//! `finstack report DIR` (DESIGN.md §6–7): the figures and one self-contained `report.html`
//! for any run directory.
//!
//! - `finstack sim` directories (`config.toml`, `trajectory.csv`, `summary.json`) get the
//!   paper's figures: tracking z_d, z and error r against t (Fig. 9 for a sine, Fig. 11 for
//!   steps), the ESO estimates ẑ1 against z and ẑ2 (Fig. 10 / Fig. 12) and the command u with
//!   the saturation limits ±u_max.
//! - `finstack run` directories add the latency percentile distribution of every `.hgrm`
//!   file with the deadline, and the `response` of every cycle (publish − release, from the
//!   telemetry in `recording.mcap`) with the deadline misses marked.
//! - A directory with only `.hgrm` files (and perhaps `bench.json`) gets the percentile plot.
//!
//! Figures go to `DIR/figures/<name>.svg` and `.png`; `DIR/report.html` inlines every SVG
//! and holds the tables of `summary.json`. Nothing in the page loads another file.

use crate::model::cycle::TrajectoryRow;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::config::Config;
use crate::data::summary::RunSummary;
use crate::data::trajectory::read_trajectory;
use crate::rt::latency::{parse_hgrm, Hgrm, Outlier};
use crate::view::plot::{
    format_us, percentile_panels_plot, time_series_plot, timeline_plot, xml_escape, Panel, PercentilePanel, PlotError,
    RefLine, Series, TimeSeriesPlot, TimelinePlot, TimelineSeries,
};
use crate::wire::samples::command_flags;

/// Sub-directory of the run directory that holds the figures.
pub const FIGURES_DIR: &str = "figures";
/// The report page, in the run directory.
pub const REPORT_HTML: &str = "report.html";
/// `.hgrm` measures in the order they are plotted and tabled (DESIGN.md §3); other `.hgrm`
/// files follow in name order.
pub const MEASURE_ORDER: [&str; 7] =
    ["wake", "compute", "response", "actuation", "state_age", "wake_co", "response_co"];
/// The bound the paper claims for |r| after the first second of the sine, mm.
pub const PAPER_ERROR_BOUND_MM: f64 = 5.0;

/// Why a report could not be written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReportError {
    /// The run directory does not exist or is not a directory.
    #[error("{path} is not a directory")]
    NotADirectory {
        /// The path given.
        path: PathBuf,
    },
    /// Neither `trajectory.csv` nor any `.hgrm` file is there.
    #[error("{dir}: nothing to report (no trajectory.csv and no .hgrm file)")]
    NothingToReport {
        /// The run directory.
        dir: PathBuf,
    },
    /// A file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file is malformed.
    #[error("{path}: {detail}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        detail: String,
    },
    /// A figure could not be drawn or written.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// A file could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// One figure, written twice.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FigureFile {
    /// Short name, the files' stem: `tracking`, `observer`, `command`, `latency`,
    /// `response_timeline`.
    pub name: String,
    /// The title drawn on it.
    pub title: String,
    /// The SVG file.
    pub svg: PathBuf,
    /// The PNG file.
    pub png: PathBuf,
}

/// What [`write_report`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReportFiles {
    /// `report.html`.
    pub html: PathBuf,
    /// The figures, in page order.
    pub figures: Vec<FigureFile>,
}

impl ReportFiles {
    /// Every file written: the page, then each figure's SVG and PNG.
    pub fn paths(&self) -> Vec<&Path> {
        let mut v = vec![self.html.as_path()];
        for f in &self.figures {
            v.push(&f.svg);
            v.push(&f.png);
        }
        v
    }

    /// The figure called `name`, if it was drawn.
    pub fn figure(&self, name: &str) -> Option<&FigureFile> {
        self.figures.iter().find(|f| f.name == name)
    }
}

/// Draws the figures of `run_dir` and writes its `report.html` (see the module doc).
pub fn write_report(run_dir: &Path) -> Result<ReportFiles, ReportError> {
    let run = RunData::load(run_dir)?;
    let fig_dir = run_dir.join(FIGURES_DIR);
    std::fs::create_dir_all(&fig_dir).map_err(|source| ReportError::Write { path: fig_dir.clone(), source })?;
    let mut figures = Vec::new();
    if let Some(rows) = &run.trajectory {
        figures.push(tracking_figure(&run, rows, &fig_dir)?);
        figures.push(observer_figure(&run, rows, &fig_dir)?);
        figures.push(command_figure(&run, rows, &fig_dir)?);
    }
    if !run.hgrms.is_empty() {
        figures.push(latency_figure(&run, &fig_dir)?);
    }
    if let Some(fig) = timeline_figure(&run, &fig_dir)? {
        figures.push(fig);
    }
    let html_path = run_dir.join(REPORT_HTML);
    let page = html_page(&run, &figures)?;
    std::fs::write(&html_path, page).map_err(|source| ReportError::Write { path: html_path.clone(), source })?;
    Ok(ReportFiles { html: html_path, figures })
}

// ---------------------------------------------------------------------------------------
// Reading the run directory.

/// The `response` of one cycle, from the telemetry of `recording.mcap`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct CycleResponse {
    k: u64,
    response_us: f64,
    miss: bool,
}

/// The fields of a telemetry message the report needs (the rest is ignored).
#[derive(Deserialize)]
struct TelemetryTiming {
    k: u64,
    release_ns: u64,
    publish_ns: u64,
    flags: u32,
}

/// What the report takes from `config.toml`.
#[derive(Debug, Clone, PartialEq)]
struct ConfigFacts {
    name: String,
    /// `[loop] period_s`, s.
    period_s: f64,
    /// `[loop] deadline_s` (default: the period), s.
    deadline_s: f64,
    /// `[loop] duration_s`, s.
    duration_s: f64,
    /// `[controller] u_max_v`, V.
    u_max_v: f64,
    /// `[reference] kind = "steps"`.
    steps: bool,
    /// `[controller] discretization`.
    discretization: String,
}

impl ConfigFacts {
    fn of(c: &Config) -> Self {
        Self {
            name: c.name.clone(),
            period_s: c.loop_.period_s,
            deadline_s: c.loop_.deadline_s(),
            duration_s: c.loop_.duration_s,
            u_max_v: c.controller.u_max_v,
            steps: matches!(c.reference, crate::config::ReferenceConfig::Steps { .. }),
            discretization: format!("{:?}", c.controller.discretization).to_lowercase(),
        }
    }

    /// The same facts from a config this version cannot load (e.g. one written by a newer
    /// finstack with fields this one does not know), read field by field; absent fields take
    /// `Config::default()`'s values. `None` if the text is not TOML at all.
    fn from_raw(text: &str) -> Option<Self> {
        let v: toml::Value = toml::from_str(text).ok()?;
        let d = Self::of(&Config::default());
        let get = |sec: &str, key: &str| v.get(sec)?.get(key).cloned();
        let num = |sec: &str, key: &str| {
            let x = get(sec, key)?;
            x.as_float().or_else(|| x.as_integer().map(|i| i as f64))
        };
        let text_of = |sec: &str, key: &str| get(sec, key)?.as_str().map(String::from);
        let period_s = num("loop", "period_s").unwrap_or(d.period_s);
        Some(Self {
            name: v.get("name").and_then(|n| n.as_str()).map_or(d.name, String::from),
            period_s,
            deadline_s: num("loop", "deadline_s").unwrap_or(period_s),
            duration_s: num("loop", "duration_s").unwrap_or(d.duration_s),
            u_max_v: num("controller", "u_max_v").unwrap_or(d.u_max_v),
            steps: text_of("reference", "kind").is_some_and(|k| k == "steps"),
            discretization: text_of("controller", "discretization").unwrap_or(d.discretization),
        })
    }
}

/// Reads `config.toml`: with [`Config::from_toml_str`], else field by field with a note.
fn read_config(path: &Path) -> Result<(ConfigFacts, Option<String>), ReportError> {
    let text = read_text(path)?;
    match Config::from_toml_str(&text) {
        Ok(c) => Ok((ConfigFacts::of(&c), None)),
        Err(e) => {
            let note =
                format!("config.toml does not load in this finstack ({e}); its settings were read field by field.");
            ConfigFacts::from_raw(&text).map(|f| (f, Some(note))).ok_or_else(|| parse_err(path, e))
        }
    }
}

/// Everything found in a run directory; `None` / empty for what is absent.
struct RunData {
    dir: PathBuf,
    name: String,
    config: Option<ConfigFacts>,
    trajectory: Option<Vec<TrajectoryRow>>,
    summary: Option<RunSummary>,
    hgrms: Vec<(String, Hgrm)>,
    /// Telemetry topic → cycles, from `recording.mcap`.
    telemetry: BTreeMap<String, Vec<CycleResponse>>,
    bench: Option<serde_json::Value>,
    /// What the page should say about missing inputs.
    notes: Vec<String>,
}

fn read_text(path: &Path) -> Result<String, ReportError> {
    std::fs::read_to_string(path).map_err(|source| ReportError::Read { path: path.to_path_buf(), source })
}

fn parse_err(path: &Path, detail: impl std::fmt::Display) -> ReportError {
    ReportError::Parse { path: path.to_path_buf(), detail: detail.to_string() }
}

impl RunData {
    fn load(dir: &Path) -> Result<Self, ReportError> {
        if !dir.is_dir() {
            return Err(ReportError::NotADirectory { path: dir.to_path_buf() });
        }
        let mut notes = Vec::new();
        let config = optional(dir, "config.toml", read_config)?.map(|(facts, note)| {
            notes.extend(note);
            facts
        });
        // trajectory.csv plus the segments of restarted loggers (trajectory.1.csv, …), one row
        // per cycle
        let mut trajectory: Option<Vec<TrajectoryRow>> = None;
        for n in 0.. {
            let name = crate::stack::logger::segment_file("trajectory", "csv", n);
            let Some(rows) = optional(dir, &name, |p| {
                let file =
                    std::fs::File::open(p).map_err(|source| ReportError::Read { path: p.to_path_buf(), source })?;
                read_trajectory(BufReader::new(file)).map_err(|e| parse_err(p, e))
            })?
            else {
                break;
            };
            trajectory.get_or_insert_with(Vec::new).extend(rows);
        }
        if let Some(rows) = &mut trajectory {
            rows.sort_by_key(|r| r.k);
            rows.dedup_by_key(|r| r.k);
        }
        let summary = optional(dir, "summary.json", |p| RunSummary::read(p).map_err(|e| parse_err(p, e)))?;
        let bench: Option<serde_json::Value> =
            optional(dir, "bench.json", |p| serde_json::from_str(&read_text(p)?).map_err(|e| parse_err(p, e)))?;
        let mut telemetry: BTreeMap<String, Vec<CycleResponse>> = BTreeMap::new();
        for path in crate::stack::logger::recording_segments(dir) {
            for (topic, cycles) in read_telemetry(&path)? {
                telemetry.entry(topic).or_default().extend(cycles);
            }
        }
        for cycles in telemetry.values_mut() {
            cycles.sort_by_key(|c| c.k);
            cycles.dedup_by_key(|c| c.k);
        }
        let hgrms = read_hgrms(dir)?;
        if trajectory.is_none() && hgrms.is_empty() {
            return Err(ReportError::NothingToReport { dir: dir.to_path_buf() });
        }
        if trajectory.is_some() && config.is_none() {
            notes.push("config.toml is absent: the command figure has no saturation limits.".into());
        }
        if dir.join("recording.mcap").is_file() && telemetry.is_empty() {
            notes.push("recording.mcap holds no telemetry: no per-cycle response timeline.".into());
        }
        let name = summary
            .as_ref()
            .map(|s| s.name.clone())
            .or_else(|| config.as_ref().map(|c| c.name.clone()))
            .or_else(|| bench.as_ref().and_then(|b| b.get("config")?.as_str().map(String::from)))
            .unwrap_or_else(|| dir.file_name().map_or("run".into(), |n| n.to_string_lossy().into_owned()));
        Ok(Self { dir: dir.to_path_buf(), name, config, trajectory, summary, hgrms, telemetry, bench, notes })
    }

    /// True for a step reference (Figs. 11–12), false for a sine (Figs. 9–10).
    fn is_step(&self) -> bool {
        if let Some(cfg) = &self.config {
            return cfg.steps;
        }
        self.summary.as_ref().is_some_and(|s| !s.tracking.steps.is_empty())
    }

    /// The deadline, µs: from `summary.json`, else `bench.json`, else `config.toml`.
    fn deadline_us(&self) -> Option<f64> {
        let from_summary = self.summary.as_ref().and_then(|s| s.deadline.as_ref()).map(|d| d.deadline_ns);
        let from_bench = || self.bench.as_ref()?.get("deadline_ns")?.as_u64();
        let from_config = || self.config.as_ref().map(|c| (c.deadline_s * 1e9).round() as u64);
        from_summary.or_else(from_bench).or_else(from_config).map(|ns| ns as f64 / 1000.0)
    }
}

/// `f(dir/name)` if that file exists, else `None`.
fn optional<T>(
    dir: &Path,
    name: &str,
    f: impl FnOnce(&Path) -> Result<T, ReportError>,
) -> Result<Option<T>, ReportError> {
    let p = dir.join(name);
    if p.is_file() {
        f(&p).map(Some)
    } else {
        Ok(None)
    }
}

/// Every `*.hgrm` in `dir`, known measures first (see [`MEASURE_ORDER`]).
fn read_hgrms(dir: &Path) -> Result<Vec<(String, Hgrm)>, ReportError> {
    let rd = std::fs::read_dir(dir).map_err(|source| ReportError::Read { path: dir.to_path_buf(), source })?;
    let mut found = Vec::new();
    for entry in rd {
        let path = entry.map_err(|source| ReportError::Read { path: dir.to_path_buf(), source })?.path();
        if path.extension().is_some_and(|e| e == "hgrm") && path.is_file() {
            let stem = path.file_stem().map_or(String::new(), |s| s.to_string_lossy().into_owned());
            let h = parse_hgrm(&read_text(&path)?).map_err(|e| parse_err(&path, e))?;
            found.push((stem, h));
        }
    }
    let rank = |name: &str| MEASURE_ORDER.iter().position(|m| *m == name).unwrap_or(MEASURE_ORDER.len());
    found.sort_by(|a, b| (rank(&a.0), &a.0).cmp(&(rank(&b.0), &b.0)));
    Ok(found)
}

/// The `response` of every cycle of every `/fin/<id>/telemetry` channel of an MCAP file.
fn read_telemetry(path: &Path) -> Result<BTreeMap<String, Vec<CycleResponse>>, ReportError> {
    let bytes = std::fs::read(path).map_err(|source| ReportError::Read { path: path.to_path_buf(), source })?;
    let mut out: BTreeMap<String, Vec<CycleResponse>> = BTreeMap::new();
    // A file cut short in the middle of a write: read up to the last complete record.
    for msg in mcap::MessageStream::new(&bytes).map_err(|e| parse_err(path, e))?.map_while(Result::ok) {
        if !msg.channel.topic.ends_with("/telemetry") || msg.channel.message_encoding != "json" {
            continue;
        }
        let t: TelemetryTiming = serde_json::from_slice(&msg.data)
            .map_err(|e| parse_err(path, format!("{} message {}: {e}", msg.channel.topic, msg.sequence)))?;
        out.entry(msg.channel.topic.clone()).or_default().push(CycleResponse {
            k: t.k,
            response_us: t.publish_ns.saturating_sub(t.release_ns) as f64 / 1000.0,
            miss: t.flags & command_flags::DEADLINE_MISS != 0,
        });
    }
    for cycles in out.values_mut() {
        cycles.sort_by_key(|c| c.k);
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// The figures.

fn figure_file(dir: &Path, name: &str, title: String) -> FigureFile {
    FigureFile { name: name.into(), svg: dir.join(format!("{name}.svg")), png: dir.join(format!("{name}.png")), title }
}

fn column(rows: &[TrajectoryRow], f: impl Fn(&TrajectoryRow) -> f64) -> Vec<f64> {
    rows.iter().map(f).collect()
}

/// Paper Fig. 9 (sine) / Fig. 11 (steps): z_d and z against t, and the error r below.
fn tracking_figure(run: &RunData, rows: &[TrajectoryRow], dir: &Path) -> Result<FigureFile, ReportError> {
    let fig_no = if run.is_step() { 11 } else { 9 };
    let fig = figure_file(dir, "tracking", format!("{}: tracking z_d, z and error r (paper Fig. {fig_no})", run.name));
    let (t, zd, z, r) =
        (column(rows, |r| r.t_s), column(rows, |r| r.z_d_mm), column(rows, |r| r.y_mm), column(rows, |r| r.r_mm));
    let bound_label = format!("±{PAPER_ERROR_BOUND_MM} mm (paper's bound after 1 s)");
    let bounds = if run.is_step() {
        vec![]
    } else {
        vec![
            RefLine { label: &bound_label, y: PAPER_ERROR_BOUND_MM },
            RefLine { label: &bound_label, y: -PAPER_ERROR_BOUND_MM },
        ]
    };
    let plot = TimeSeriesPlot {
        title: &fig.title,
        x_label: "t (s)",
        x: &t,
        panels: vec![
            Panel {
                y_label: "position (mm)",
                series: vec![Series { label: "z_d (reference)", y: &zd }, Series { label: "z (measured)", y: &z }],
                ref_lines: vec![],
            },
            Panel {
                y_label: "r = z_d − z (mm)",
                series: vec![Series { label: "r (error)", y: &r }],
                ref_lines: bounds,
            },
        ],
    };
    time_series_plot(&plot, &fig.svg, &fig.png)?;
    Ok(fig)
}

/// Paper Fig. 10 / Fig. 12: the ESO estimate ẑ1 against the output z, and ẑ2 below.
fn observer_figure(run: &RunData, rows: &[TrajectoryRow], dir: &Path) -> Result<FigureFile, ReportError> {
    let fig_no = if run.is_step() { 12 } else { 10 };
    let fig =
        figure_file(dir, "observer", format!("{}: ESO estimates ẑ1 against z, and ẑ2 (paper Fig. {fig_no})", run.name));
    let (t, z, z1, z2) =
        (column(rows, |r| r.t_s), column(rows, |r| r.y_mm), column(rows, |r| r.z1_hat_mm), column(rows, |r| r.z2_hat));
    let plot = TimeSeriesPlot {
        title: &fig.title,
        x_label: "t (s)",
        x: &t,
        panels: vec![
            Panel {
                y_label: "position (mm)",
                series: vec![Series { label: "z (measured)", y: &z }, Series { label: "ẑ1 (ESO estimate)", y: &z1 }],
                ref_lines: vec![],
            },
            Panel {
                y_label: "ẑ2 (mm/s)",
                series: vec![Series { label: "ẑ2 (extended state)", y: &z2 }],
                ref_lines: vec![],
            },
        ],
    };
    time_series_plot(&plot, &fig.svg, &fig.png)?;
    Ok(fig)
}

/// The command u(t) with the saturation limits ±u_max_v of `[controller]`.
fn command_figure(run: &RunData, rows: &[TrajectoryRow], dir: &Path) -> Result<FigureFile, ReportError> {
    let fig = figure_file(dir, "command", format!("{}: control input u and saturation limits ±u_max", run.name));
    let (t, u) = (column(rows, |r| r.t_s), column(rows, |r| r.u_v));
    let u_max = run.config.as_ref().map(|c| c.u_max_v);
    let label = u_max.map(|m| format!("±u_max = {m} V")).unwrap_or_default();
    let limits = u_max.map_or(vec![], |m| vec![RefLine { label: &label, y: m }, RefLine { label: &label, y: -m }]);
    let plot = TimeSeriesPlot {
        title: &fig.title,
        x_label: "t (s)",
        x: &t,
        panels: vec![Panel {
            y_label: "u (V)",
            series: vec![Series { label: "u (command)", y: &u }],
            ref_lines: limits,
        }],
    };
    time_series_plot(&plot, &fig.svg, &fig.png)?;
    Ok(fig)
}

/// Measures that no deadline applies to, drawn in a panel of their own: `state_age` is about
/// one period by design (lockstep: the state for t_k is computed right after command k−1),
/// which on the deadline's axis would read as a near-miss.
pub const NO_DEADLINE_MEASURES: [&str; 1] = ["state_age"];

/// A labelled percentile distribution.
type Curve<'a> = (&'a str, &'a Hgrm);

/// The percentile distribution of every `.hgrm` file: the latencies with the deadline in one
/// panel, `state_age` on its own axis below.
fn latency_figure(run: &RunData, dir: &Path) -> Result<FigureFile, ReportError> {
    let fig = figure_file(dir, "latency", format!("{}: latency percentile distribution", run.name));
    let (ages, latencies): (Vec<Curve<'_>>, Vec<Curve<'_>>) = run
        .hgrms
        .iter()
        .map(|(n, h)| (n.as_str(), h))
        .partition(|(n, _)| NO_DEADLINE_MEASURES.iter().any(|m| n.strip_suffix("_co").unwrap_or(n) == *m));
    let panels = [
        PercentilePanel { y_label: "latency (µs, log)", curves: latencies, deadline_us: run.deadline_us() },
        PercentilePanel { y_label: "state age (µs, log)", curves: ages, deadline_us: None },
    ];
    percentile_panels_plot(&fig.title, &panels, &fig.svg, &fig.png)?;
    Ok(fig)
}

/// `response` per cycle from the recording, misses marked; `None` without telemetry.
fn timeline_figure(run: &RunData, dir: &Path) -> Result<Option<FigureFile>, ReportError> {
    if run.telemetry.values().all(Vec::is_empty) {
        return Ok(None);
    }
    let fig = figure_file(dir, "response_timeline", format!("{}: response per cycle (publish − release)", run.name));
    let points: Vec<(String, Vec<(f64, f64)>)> = run
        .telemetry
        .iter()
        .map(|(topic, cycles)| {
            let fin = topic.trim_start_matches('/').trim_end_matches("/telemetry").replace('/', " ");
            (format!("response, {fin}"), cycles.iter().map(|c| (c.k as f64, c.response_us)).collect())
        })
        .collect();
    let marks: Vec<(f64, f64)> =
        run.telemetry.values().flatten().filter(|c| c.miss).map(|c| (c.k as f64, c.response_us)).collect();
    let deadline = run.deadline_us();
    let deadline_label = deadline.map(|d| format!("deadline {}", format_us(d))).unwrap_or_default();
    let plot = TimelinePlot {
        title: &fig.title,
        x_label: "cycle k",
        y_label: "response (µs, log)",
        series: points.iter().map(|(l, p)| TimelineSeries { label: l, points: p }).collect(),
        marks: &marks,
        mark_label: "deadline miss",
        threshold: deadline.map(|y| RefLine { label: &deadline_label, y }),
        log_y: true,
    };
    timeline_plot(&plot, &fig.svg, &fig.png)?;
    Ok(Some(fig))
}

// ---------------------------------------------------------------------------------------
// The page.

const STYLE: &str = "body{font-family:'DejaVu Sans',Verdana,sans-serif;margin:2em auto;max-width:1250px;color:#222;\
padding:0 1em}h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}\
table{border-collapse:collapse;margin:.6em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}\
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}figure{margin:1.2em 0}\
figure svg{width:100%;height:auto;border:1px solid #ddd}figcaption{font-size:.9em;color:#555}\
.warn{color:#b00;font-weight:bold}pre{background:#f7f7f7;padding:.6em;overflow-x:auto}.meta{color:#555}";

fn esc(s: &str) -> String {
    xml_escape(s)
}

/// An HTML table; cells are escaped.
fn table(headers: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = String::from("<table><tr>");
    for h in headers {
        let _ = write!(s, "<th>{}</th>", esc(h));
    }
    s.push_str("</tr>\n");
    for row in rows {
        s.push_str("<tr>");
        for cell in row {
            let _ = write!(s, "<td>{}</td>", esc(cell));
        }
        s.push_str("</tr>\n");
    }
    s.push_str("</table>\n");
    s
}

fn kv_table(rows: &[(&str, String)]) -> String {
    let rows: Vec<Vec<String>> = rows.iter().map(|(k, v)| vec![k.to_string(), v.clone()]).collect();
    table(&["", "value"], &rows)
}

fn mm(v: f64) -> String {
    format!("{v:.4} mm")
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

fn html_page(run: &RunData, figures: &[FigureFile]) -> Result<String, ReportError> {
    let mut body = header_html(run);
    if let Some(s) = &run.summary {
        body += &tracking_html(s, run);
    }
    body += &latency_html(run);
    body += &deadline_html(run);
    body += &figures_html(figures)?;
    body += &faults_html(run);
    body += &platform_html(run);
    body += &other_sections_html(run);
    Ok(format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>finstack report: {}</title>\n\
         <style>{STYLE}</style>\n</head>\n<body>\n{body}</body>\n</html>\n",
        esc(&run.name)
    ))
}

fn header_html(run: &RunData) -> String {
    let mut s = format!("<h1>finstack report: {}</h1>\n", esc(&run.name));
    let kind = run
        .summary
        .as_ref()
        .map_or_else(|| if run.bench.is_some() { "bench".into() } else { "—".into() }, |s| s.kind.clone());
    let cycles = run.summary.as_ref().map_or_else(|| "—".into(), |s| s.cycles.to_string());
    let _ = writeln!(
        s,
        "<p class=\"meta\">kind <b>{}</b> · {} cycles · directory <code>{}</code> · finstack {}</p>",
        esc(&kind),
        esc(&cycles),
        esc(&run.dir.display().to_string()),
        env!("CARGO_PKG_VERSION")
    );
    if let Some(p) = run.summary.as_ref().and_then(|s| s.platform.as_ref()) {
        let _ = writeln!(s, "<p class=\"meta\">host: {}</p>", esc(&p.host.one_line()));
    }
    if let Some(cfg) = &run.config {
        let _ = writeln!(
            s,
            "<p class=\"meta\">period {} · deadline {} · duration {} s · u_max {} V · discretisation {}</p>",
            format_us(cfg.period_s * 1e6),
            format_us(cfg.deadline_s * 1e6),
            cfg.duration_s,
            cfg.u_max_v,
            esc(&cfg.discretization)
        );
    }
    for n in &run.notes {
        let _ = writeln!(s, "<p class=\"warn\">{}</p>", esc(n));
    }
    s
}

fn tracking_html(s: &RunSummary, run: &RunData) -> String {
    let t = &s.tracking;
    let figure = |v: f64| if t.no_data_after_1s() { "no data (run shorter than 1 s)".to_string() } else { mm(v) };
    let mut rows = vec![
        ("max |r| after 1 s", figure(t.max_abs_error_after_1s_mm)),
        ("RMS r after 1 s", figure(t.rms_error_after_1s_mm)),
        ("max |ẑ1 − z| after 1 s", figure(t.max_abs_observer_error_after_1s_mm)),
    ];
    if let (Some(cfg), Some(traj)) = (&run.config, &run.trajectory) {
        let m = cfg.u_max_v;
        let sat = traj.iter().filter(|r| r.u_v.abs() >= m - 1e-9).count();
        rows.push(("cycles with u at ±u_max", format!("{sat} of {}", traj.len())));
    }
    let mut html = "<h2>Tracking</h2>\n".to_string();
    if !t.steps.is_empty() {
        // A step reference is judged by its steps; max |r| there is mostly the step size.
        let steps: Vec<Vec<String>> = t
            .steps
            .iter()
            .map(|st| {
                vec![
                    format!("{:.2}", st.t_s),
                    format!("{:.2}", st.target_mm),
                    st.response_time_s.map_or("not settled".into(), |v| format!("{v:.3}")),
                    format!("{:.4}", st.overshoot_mm),
                    format!("{:.6}", st.steady_state_error_mm),
                ]
            })
            .collect();
        html += "<h3>Steps</h3>\n";
        html += &table(
            &["step at (s)", "target (mm)", "response time (s)", "overshoot (mm)", "steady-state error (mm)"],
            &steps,
        );
        html += "<h3>Whole run</h3>\n<p class=\"meta\">r jumps by the step size at every step, so max |r| is \
                 mostly the largest step.</p>\n";
    }
    html += &kv_table(&rows);
    html
}

/// Latency per measure: from `summary.json`, else from the `.hgrm` files themselves.
fn latency_html(run: &RunData) -> String {
    let headers = ["measure", "count", "min (µs)", "p50 (µs)", "p99 (µs)", "p99.9 (µs)", "p99.99 (µs)", "max (µs)"];
    if let Some(lat) = run.summary.as_ref().and_then(|s| s.latency_ns.as_ref()) {
        let rank = |n: &str| MEASURE_ORDER.iter().position(|m| *m == n).unwrap_or(MEASURE_ORDER.len());
        let mut names: Vec<&String> = lat.keys().collect();
        names.sort_by_key(|n| (rank(n), n.as_str()));
        let rows: Vec<Vec<String>> = names
            .iter()
            .map(|n| {
                let f = &lat[*n];
                vec![
                    (*n).clone(),
                    f.count.to_string(),
                    us(f.min),
                    us(f.p50),
                    us(f.p99),
                    us(f.p999),
                    us(f.p9999),
                    us(f.max),
                ]
            })
            .collect();
        return format!("<h2>Latency</h2>\n{}", table(&headers, &rows));
    }
    if run.hgrms.is_empty() {
        return String::new();
    }
    let q = |h: &Hgrm, p: f64| hgrm_value_at(h, p).map_or("—".into(), |v| format!("{v:.1}"));
    let rows: Vec<Vec<String>> = run
        .hgrms
        .iter()
        .map(|(n, h)| {
            let min = h.rows.first().map_or("—".into(), |r| format!("{:.1}", r.value_us));
            vec![
                n.clone(),
                h.total_count.to_string(),
                min,
                q(h, 0.5),
                q(h, 0.99),
                q(h, 0.999),
                q(h, 0.9999),
                format!("{:.1}", h.max_us),
            ]
        })
        .collect();
    format!("<h2>Latency (from the .hgrm files)</h2>\n{}", table(&headers, &rows))
}

/// The value of the first `.hgrm` row at or above quantile `q`, µs.
pub fn hgrm_value_at(h: &Hgrm, q: f64) -> Option<f64> {
    h.rows.iter().find(|r| r.quantile >= q).map(|r| r.value_us)
}

fn outlier_rows(events: &[Outlier]) -> Vec<Vec<String>> {
    events.iter().map(|e| vec![e.k.to_string(), e.release_ns.to_string(), us(e.value_ns)]).collect()
}

fn deadline_html(run: &RunData) -> String {
    let Some(d) = run.summary.as_ref().and_then(|s| s.deadline.as_ref()) else { return String::new() };
    let rows = [
        ("deadline", format_us(d.deadline_ns as f64 / 1000.0)),
        ("misses", d.misses.to_string()),
        ("… by response (controller)", d.response_misses.to_string()),
        ("… by actuation (valve driver)", d.actuation_misses.to_string()),
        ("skipped periods", d.skipped_periods.to_string()),
    ];
    let mut s = format!("<h2>Deadline</h2>\n{}", kv_table(&rows));
    let headers = ["cycle k", "release (ns, CLOCK_MONOTONIC)", "value (µs)"];
    if !d.miss_events.is_empty() {
        s += "<h3>Misses by cycle</h3>\n";
        s += &table(&headers, &outlier_rows(&d.miss_events));
    }
    if !d.skip_events.is_empty() {
        s += "<h3>Skips by cycle</h3>\n";
        s += &table(&headers, &outlier_rows(&d.skip_events));
    }
    s
}

fn figures_html(figures: &[FigureFile]) -> Result<String, ReportError> {
    if figures.is_empty() {
        return Ok(String::new());
    }
    let mut s = String::from("<h2>Figures</h2>\n");
    for f in figures {
        let svg = read_text(&f.svg)?;
        let file = |p: &Path| p.file_name().map_or(String::new(), |n| format!("{FIGURES_DIR}/{}", n.to_string_lossy()));
        let _ = write!(
            s,
            "<figure id=\"fig-{}\">\n{}\n<figcaption>{} — {} and {}</figcaption>\n</figure>\n",
            esc(&f.name),
            svg.trim(),
            esc(&f.title),
            esc(&file(&f.svg)),
            esc(&file(&f.png))
        );
    }
    Ok(s)
}

fn faults_html(run: &RunData) -> String {
    let Some(f) = run.summary.as_ref().and_then(|s| s.faults.as_ref()) else { return String::new() };
    let rows = [
        ("stale states", f.stale_states.to_string()),
        ("held cycles", f.held_cycles.to_string()),
        ("rejected commands", f.rejected_commands.to_string()),
        ("out-of-step valve samples (lockstep)", f.out_of_step.to_string()),
    ];
    let topics: Vec<Vec<String>> = f
        .recorded_samples
        .iter()
        .map(|(t, n)| vec![t.clone(), n.to_string(), f.lost_samples.get(t).copied().unwrap_or(0).to_string()])
        .collect();
    format!("<h2>Faults</h2>\n{}{}", kv_table(&rows), table(&["topic", "recorded", "lost"], &topics))
}

fn platform_html(run: &RunData) -> String {
    let Some(p) = run.summary.as_ref().and_then(|s| s.platform.as_ref()) else { return String::new() };
    let h = &p.host;
    let rows = [
        ("host", h.hostname.clone()),
        ("kernel", format!("{} {}", h.kernel_release, h.kernel_version)),
        ("preemption", h.preempt_model.clone()),
        ("CPU", h.cpu_model.clone()),
        ("cores", h.cores.to_string()),
        ("virtual machine", if h.virtualized { "yes" } else { "no" }.to_string()),
        ("sched_rt_runtime_us", h.sched_rt_runtime_us.map_or("—".into(), |v| v.to_string())),
    ];
    let procs: Vec<Vec<String>> = p
        .processes
        .iter()
        .map(|(name, rt)| {
            vec![
                name.clone(),
                rt.policy.clone(),
                rt.priority.to_string(),
                rt.core.map_or("unpinned".into(), |c| c.to_string()),
                if rt.mlockall { "yes" } else { "NO" }.into(),
                if rt.cpu_dma_latency_held { "yes" } else { "no" }.into(),
                rt.warnings.join("; "),
            ]
        })
        .collect();
    let mut s = format!(
        "<h2>Platform</h2>\n{}{}",
        kv_table(&rows),
        table(&["process", "policy", "priority", "core", "mlockall", "cpu_dma_latency 0", "warnings"], &procs)
    );
    if let Some(a) = p.loop_allocations {
        let _ = writeln!(
            s,
            "<p>controller loop: {} system-allocator calls; {} iceoryx2 per-sample blocks from the fixed pool \
             (high-water {})</p>",
            a.rt_system_allocations, a.pool_allocations, a.pool_high_water
        );
    }
    s
}

/// `bench.json`, which this page has no table for, as pretty JSON.
fn other_sections_html(run: &RunData) -> String {
    let Some(b) = &run.bench else { return String::new() };
    let text = serde_json::to_string_pretty(b).unwrap_or_default();
    format!("<h2>Other data</h2>\n<details><summary>bench.json</summary><pre>{}</pre></details>\n", esc(&text))
}
