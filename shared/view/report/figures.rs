//! The report's figures: the paper's Figs. 9–12 and u with ±u_max from the trajectory, the
//! latency percentile distribution from the `.hgrm` files and the per-cycle response from the
//! recording; for a several-fin directory also the tracking error of every fin as small
//! multiples and the travelling wave as a fin × time heat map of z. Each is named, titled and written through [`draw_figure`], so that every figure
//! lands in the same place with the same two files.

use std::path::Path;

use super::load::RunData;
use super::{FigureFile, ReportError, PAPER_ERROR_BOUND_MM};
use crate::plot::{
    format_us, heat_map_plot, percentile_panels_plot, small_multiples_plot, time_series_plot, timeline_plot, HeatCell,
    HeatMapPlot, HeatRow, Panel, PercentilePanel, PlotError, RefLine, Series, SmallMultiplesPlot, SmallPanel,
    TimeSeriesPlot, TimelineMarks, TimelinePlot, TimelineSeries, MAX_HEAT_COLUMNS,
};
use finstack_data::attribution::Cause;
use finstack_model::cycle::TrajectoryRow;
use finstack_rt::latency::Hgrm;

/// Measures that no deadline applies to, drawn in a panel of their own: `state_age` is about
/// one period by design (lockstep: the state for t_k is computed right after command k−1),
/// which on the deadline's axis would read as a near-miss.
pub const NO_DEADLINE_MEASURES: [&str; 1] = ["state_age"];

/// Every figure `run` has data for, in page order.
pub(super) fn draw_all(run: &RunData, dir: &Path) -> Result<Vec<FigureFile>, ReportError> {
    let mut figures = Vec::new();
    if let Some(rows) = &run.trajectory {
        figures.push(tracking_figure(run, rows, dir)?);
        figures.push(observer_figure(run, rows, dir)?);
        figures.push(command_figure(run, rows, dir)?);
    }
    if run.fins.len() > 1 {
        figures.push(fin_errors_figure(run, dir)?);
        figures.push(wave_figure(run, dir)?);
    }
    if !run.hgrms.is_empty() {
        figures.push(latency_figure(run, dir)?);
    }
    if !run.telemetry.values().all(Vec::is_empty) {
        figures.push(timeline_figure(run, dir)?);
    }
    Ok(figures)
}

/// Writes the figure `name` (`dir/<name>.svg` and `.png`) titled `title`, drawn by
/// `draw(title, svg, png)`.
fn draw_figure(
    dir: &Path,
    name: &str,
    title: String,
    draw: impl FnOnce(&str, &Path, &Path) -> Result<(), PlotError>,
) -> Result<FigureFile, ReportError> {
    let fig = FigureFile {
        name: name.into(),
        svg: dir.join(format!("{name}.svg")),
        png: dir.join(format!("{name}.png")),
        title,
    };
    draw(&fig.title, &fig.svg, &fig.png)?;
    Ok(fig)
}

/// A column of `trajectory.csv`.
type Column = fn(&TrajectoryRow) -> f64;

/// One panel of a trajectory figure: labelled columns against t.
struct TrajectoryPanel<'a> {
    y_label: &'a str,
    series: Vec<(&'a str, Column)>,
    ref_lines: Vec<RefLine<'a>>,
}

/// A figure of trajectory columns against t, one [`TrajectoryPanel`] below the other.
fn trajectory_figure(
    dir: &Path,
    name: &str,
    title: String,
    rows: &[TrajectoryRow],
    panels: Vec<TrajectoryPanel<'_>>,
) -> Result<FigureFile, ReportError> {
    let t: Vec<f64> = rows.iter().map(|r| r.t_s).collect();
    let columns: Vec<Vec<Vec<f64>>> =
        panels.iter().map(|p| p.series.iter().map(|(_, f)| rows.iter().map(f).collect()).collect()).collect();
    draw_figure(dir, name, title, |title, svg, png| {
        let panels = panels
            .iter()
            .zip(&columns)
            .map(|(p, ys)| Panel {
                y_label: p.y_label,
                series: p.series.iter().zip(ys).map(|((label, _), y)| Series { label, y }).collect(),
                ref_lines: p.ref_lines.clone(),
            })
            .collect();
        time_series_plot(&TimeSeriesPlot { title, x_label: "t (s)", x: &t, panels }, svg, png)
    })
}

/// Whose trajectory the paper's figures show: the run's name, and in a several-fin directory
/// also the fin (the one with the largest max |r| after 1 s).
fn subject(run: &RunData) -> String {
    match run.focus_fin {
        Some(id) => format!("{}, fin {id} (largest max |r| of {} fins)", run.name, run.fins.len()),
        None => run.name.clone(),
    }
}

/// A pair of lines at ±`y` that share `label` (and so one legend entry).
fn plus_minus(label: &str, y: f64) -> Vec<RefLine<'_>> {
    vec![RefLine { label, y }, RefLine { label, y: -y }]
}

/// Paper Fig. 9 (sine) / Fig. 11 (steps): z_d and z against t, and the error r below.
fn tracking_figure(run: &RunData, rows: &[TrajectoryRow], dir: &Path) -> Result<FigureFile, ReportError> {
    let fig_no = if run.is_step() { 11 } else { 9 };
    let title = format!("{}: tracking z_d, z and error r (paper Fig. {fig_no})", subject(run));
    let bound_label = format!("±{PAPER_ERROR_BOUND_MM} mm (paper's bound after 1 s)");
    // the paper's bound is a claim about the sine only
    let bounds = if run.is_step() { vec![] } else { plus_minus(&bound_label, PAPER_ERROR_BOUND_MM) };
    let panels = vec![
        TrajectoryPanel {
            y_label: "position (mm)",
            series: vec![("z_d (reference)", |r| r.z_d_mm), ("z (measured)", |r| r.y_mm)],
            ref_lines: vec![],
        },
        TrajectoryPanel { y_label: "r = z_d − z (mm)", series: vec![("r (error)", |r| r.r_mm)], ref_lines: bounds },
    ];
    trajectory_figure(dir, "tracking", title, rows, panels)
}

/// Paper Fig. 10 / Fig. 12: the ESO estimate ẑ1 against the output z, and ẑ2 below.
fn observer_figure(run: &RunData, rows: &[TrajectoryRow], dir: &Path) -> Result<FigureFile, ReportError> {
    let fig_no = if run.is_step() { 12 } else { 10 };
    let title = format!("{}: ESO estimates ẑ1 against z, and ẑ2 (paper Fig. {fig_no})", subject(run));
    let panels = vec![
        TrajectoryPanel {
            y_label: "position (mm)",
            series: vec![("z (measured)", |r| r.y_mm), ("ẑ1 (ESO estimate)", |r| r.z1_hat_mm)],
            ref_lines: vec![],
        },
        TrajectoryPanel {
            y_label: "ẑ2 (mm/s)",
            series: vec![("ẑ2 (extended state)", |r| r.z2_hat)],
            ref_lines: vec![],
        },
    ];
    trajectory_figure(dir, "observer", title, rows, panels)
}

/// The command u(t) with the saturation limits ±u_max_v of `[controller]` (none without
/// `config.toml`).
fn command_figure(run: &RunData, rows: &[TrajectoryRow], dir: &Path) -> Result<FigureFile, ReportError> {
    let title = format!("{}: control input u and saturation limits ±u_max", subject(run));
    let u_max = run.config.as_ref().map(|c| c.u_max_v);
    let label = u_max.map(|m| format!("±u_max = {m} V")).unwrap_or_default();
    let limits = u_max.map_or(vec![], |m| plus_minus(&label, m));
    let panels =
        vec![TrajectoryPanel { y_label: "u (V)", series: vec![("u (command)", |r| r.u_v)], ref_lines: limits }];
    trajectory_figure(dir, "command", title, rows, panels)
}

/// The tracking error r of every fin, one small panel each on shared axes, with the paper's
/// ±5 mm bound for a sine.
fn fin_errors_figure(run: &RunData, dir: &Path) -> Result<FigureFile, ReportError> {
    let title = format!("{}: tracking error r per fin ({} fins, shared axes)", run.name, run.fins.len());
    let columns: Vec<(String, Vec<f64>, Vec<f64>)> = run
        .fins
        .iter()
        .map(|f| {
            (format!("fin {}", f.id), f.rows.iter().map(|r| r.t_s).collect(), f.rows.iter().map(|r| r.r_mm).collect())
        })
        .collect();
    let bound_label = format!("±{PAPER_ERROR_BOUND_MM} mm (paper's bound after 1 s)");
    let bounds = if run.is_step() { vec![] } else { plus_minus(&bound_label, PAPER_ERROR_BOUND_MM) };
    draw_figure(dir, "fin_errors", title, |title, svg, png| {
        let plot = SmallMultiplesPlot {
            title,
            x_label: "t (s)",
            y_label: "r (mm)",
            series_label: "r = z_d − z",
            panels: columns.iter().map(|(caption, x, y)| SmallPanel { caption, x, y }).collect(),
            ref_lines: bounds.clone(),
        };
        small_multiples_plot(&plot, svg, png)
    })
}

/// The travelling wave: z of every fin against t as a heat map, fin 0 on top, each cell the
/// mean z of its cycles.
fn wave_figure(run: &RunData, dir: &Path) -> Result<FigureFile, ReportError> {
    let period_s = |rows: &[TrajectoryRow]| {
        run.config.as_ref().map(|c| c.period_s).or_else(|| Some(rows.get(1)?.t_s - rows.first()?.t_s)).unwrap_or(0.0)
    };
    let cells: Vec<Vec<HeatCell>> = run
        .fins
        .iter()
        .map(|f| {
            let t: Vec<f64> = f.rows.iter().map(|r| r.t_s).collect();
            let z: Vec<f64> = f.rows.iter().map(|r| r.y_mm).collect();
            HeatCell::binned(&t, &z, period_s(&f.rows), MAX_HEAT_COLUMNS)
        })
        .collect();
    let wave = match &run.config {
        Some(c) if !c.steps => format!(", phase step {:.1}° per fin", c.phase_step_rad.to_degrees()),
        _ => String::new(),
    };
    let title = format!("{}: travelling wave, z per fin against t{wave}", run.name);
    draw_figure(dir, "wave", title, |title, svg, png| {
        let rows = run.fins.iter().zip(&cells).map(|(f, cells)| HeatRow { label: f.id.to_string(), cells }).collect();
        let plot = HeatMapPlot { title, x_label: "t (s)", y_label: "fin", value_label: "z (mm)", rows };
        heat_map_plot(&plot, svg, png)
    })
}

/// A labelled percentile distribution.
type Curve<'a> = (&'a str, &'a Hgrm);

/// The percentile distribution of every `.hgrm` file: the latencies with the deadline in one
/// panel, `state_age` on its own axis below.
fn latency_figure(run: &RunData, dir: &Path) -> Result<FigureFile, ReportError> {
    let (ages, latencies): (Vec<Curve<'_>>, Vec<Curve<'_>>) = run
        .hgrms
        .iter()
        .map(|(n, h)| (n.as_str(), h))
        .partition(|(n, _)| NO_DEADLINE_MEASURES.iter().any(|m| n.strip_suffix("_co").unwrap_or(n) == *m));
    let panels = [
        PercentilePanel { y_label: "latency (µs, log)", curves: latencies, deadline_us: run.deadline_us() },
        PercentilePanel { y_label: "state age (µs, log)", curves: ages, deadline_us: None },
    ];
    let title = format!("{}: latency percentile distribution", run.name);
    draw_figure(dir, "latency", title, |title, svg, png| percentile_panels_plot(title, &panels, svg, png))
}

/// (k, value) of a marked cycle.
type Point = (f64, f64);

/// `response` per cycle of every fin from the recording, deadline misses marked.
fn timeline_figure(run: &RunData, dir: &Path) -> Result<FigureFile, ReportError> {
    let points: Vec<(String, Vec<(f64, f64)>)> = run
        .telemetry
        .iter()
        .map(|(topic, cycles)| {
            let fin = topic.trim_start_matches('/').trim_end_matches("/telemetry").replace('/', " ");
            (format!("response, {fin}"), cycles.iter().map(|c| (c.k as f64, c.response_us)).collect())
        })
        .collect();
    // Each miss marked by its cause (summary.json's attribution): the stack's own in red, the
    // platform's in grey, the unexplained in violet (a miss without an attributed event, one
    // past the kept ones, counts as unexplained).
    let cause_of: std::collections::BTreeMap<u64, Cause> = run
        .summary
        .as_ref()
        .and_then(|s| s.deadline.as_ref())
        .map(|d| d.miss_events.iter().map(|e| (e.k, e.cause)).collect())
        .unwrap_or_default();
    let (mut stack_marks, mut platform_marks, mut unexplained_marks) = (Vec::new(), Vec::new(), Vec::new());
    for c in run.telemetry.values().flatten().filter(|c| c.miss) {
        let point: Point = (c.k as f64, c.response_us);
        match cause_of.get(&c.k).copied().unwrap_or_default() {
            Cause::Stack => stack_marks.push(point),
            Cause::Platform => platform_marks.push(point),
            Cause::Unexplained => unexplained_marks.push(point),
        }
    }
    let deadline = run.deadline_us();
    let deadline_label = deadline.map(|d| format!("deadline {}", format_us(d))).unwrap_or_default();
    let title = format!("{}: response per cycle (publish − release)", run.name);
    draw_figure(dir, "response_timeline", title, |title, svg, png| {
        let plot = TimelinePlot {
            title,
            x_label: "cycle k",
            y_label: "response (µs, log)",
            series: points.iter().map(|(label, points)| TimelineSeries { label, points }).collect(),
            marks: vec![
                TimelineMarks { label: "miss, the stack's own", points: &stack_marks },
                TimelineMarks { label: "miss, the platform's", points: &platform_marks },
                TimelineMarks { label: "miss, unexplained", points: &unexplained_marks },
            ],
            threshold: deadline.map(|y| RefLine { label: &deadline_label, y }),
            log_y: true,
        };
        timeline_plot(&plot, svg, png)
    })
}
