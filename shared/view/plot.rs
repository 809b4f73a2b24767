//! Figures (DESIGN.md §7): time-series panels, HdrHistogram percentile distributions and
//! per-cycle timelines, each written as an SVG and a PNG that look the same and show readable
//! text on a machine with no fonts installed.
//!
//! Text never depends on the viewer: DejaVu Sans (Bitstream Vera licence,
//! `assets/fonts/DejaVuSans-LICENSE.txt`) is compiled into the binary and is the only font the
//! figures are set in. plotters draws each figure once, as SVG; usvg sets its text with the
//! embedded font and resvg rasterises the result into the PNG, while the SVG file gets the
//! same glyph outlines (`<path>`), with plotters' `<text>` invisibly on top so that labels
//! can be searched and selected. The figure title is also the SVG's `<title>`.
//!
//! ```no_run
//! use finstack::view::plot::{time_series_plot, Panel, RefLine, Series, TimeSeriesPlot};
//! let t: Vec<f64> = (0..=1000).map(|k| k as f64 * 0.01).collect(); // 10 ms period, s
//! let u: Vec<f64> = t.iter().map(|t| 12.0 * (0.4 * std::f64::consts::PI * t).sin()).collect();
//! let plot = TimeSeriesPlot {
//!     title: "control input",
//!     x_label: "t (s)",
//!     x: &t,
//!     panels: vec![Panel {
//!         y_label: "u (V)",
//!         series: vec![Series { label: "u", y: &u }],
//!         ref_lines: vec![RefLine { label: "+u_max", y: 10.0 }, RefLine { label: "−u_max", y: -10.0 }],
//!     }],
//! };
//! time_series_plot(&plot, "u.svg".as_ref(), "u.png".as_ref())?;
//! # Ok::<(), finstack::view::plot::PlotError>(())
//! ```

use std::path::{Path, PathBuf};

use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::rt::latency::Hgrm;

mod output;
use output::FONT_FAMILY;

/// The embedded font: DejaVu Sans (Bitstream Vera licence, see `assets/fonts/`).
pub const FONT_TTF: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Width of every figure, px (SVG user units and PNG pixels alike).
pub const FIGURE_WIDTH_PX: u32 = 1200;
/// Height of a one-panel figure, px.
pub const PANEL_FIGURE_HEIGHT_PX: u32 = 640;
/// Height added by each further stacked panel, px.
pub const EXTRA_PANEL_HEIGHT_PX: u32 = 380;
/// Largest number of points drawn per series: longer series are reduced to the minimum and
/// maximum of each of `MAX_DRAWN_POINTS / 2` consecutive buckets, so extremes are kept.
pub const MAX_DRAWN_POINTS: usize = 4000;

/// Font sizes (em), px.
const TITLE_PX: f64 = 26.0;
const AXIS_DESC_PX: f64 = 19.0;
const TICK_PX: f64 = 15.5;
const LEGEND_PX: f64 = 15.5;
/// Height of one legend row, px.
const LEGEND_ROW_PX: i32 = 27;
/// plotters measures text (with the registered embedded font) taking its size as the line
/// height, but writes it into the SVG as the em size: DejaVu Sans' line height (ascent −
/// descent) is 2384 of its 2048 units per em, so the drawn text is this much wider than measured.
const DRAWN_PER_MEASURED_WIDTH: f64 = 2384.0 / 2048.0;
const LINE_WIDTH_PX: u32 = 2;

/// Series colours (Tableau 10 without its red, which marks deadlines and misses).
const PALETTE: [RGBColor; 9] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0xe3, 0x77, 0xc2),
    RGBColor(0xbc, 0xbd, 0x22),
    RGBColor(0x17, 0xbe, 0xcf),
    RGBColor(0x7f, 0x7f, 0x7f),
];
/// Curves of a percentile plot named `<measure>_co` (coordinated-omission corrected,
/// DESIGN.md §3) are drawn dashed in the colour of `<measure>`.
const CO_SUFFIX: &str = "_co";
/// Deadline lines and deadline misses.
const ALERT: RGBColor = RGBColor(0xd6, 0x27, 0x28);
/// Other reference lines.
const REFERENCE: RGBColor = RGBColor(0x33, 0x33, 0x33);

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlotError {
    /// Nothing to draw: no series, no finite point, or an empty histogram.
    #[error("figure {title:?}: no data to plot ({what})")]
    NoData {
        /// The figure's title.
        title: String,
        /// What was empty.
        what: String,
    },
    /// The series handed in do not fit together (e.g. a series longer than the shared x).
    #[error("figure {title:?}: {detail}")]
    BadInput {
        /// The figure's title.
        title: String,
        /// The mismatch.
        detail: String,
    },
    /// The embedded font could not be parsed (a corrupt build).
    #[error("the embedded font cannot be read")]
    Font,
    /// Drawing failed (a plotters error).
    #[error("drawing {path}: {detail}")]
    Draw {
        /// The figure file being drawn.
        path: PathBuf,
        /// The plotters error.
        detail: String,
    },
    /// The file could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// One named curve of a [`Panel`]: `y[i]` is plotted at the plot's `x[i]`; non-finite values
/// are left out.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    /// Legend text.
    pub label: &'a str,
    /// Values, in the panel's y unit; at most as many as the shared x.
    pub y: &'a [f64],
}

/// A horizontal reference line (e.g. ±u_max or a deadline), drawn dashed and named in the
/// legend.
#[derive(Debug, Clone, Copy)]
pub struct RefLine<'a> {
    /// Legend text, with the value and unit if useful (`"deadline 10 ms"`).
    pub label: &'a str,
    /// Height, in the axis unit.
    pub y: f64,
}

/// One stacked panel of a [`TimeSeriesPlot`].
#[derive(Debug, Clone)]
pub struct Panel<'a> {
    /// y-axis description with unit, e.g. `"z (mm)"`.
    pub y_label: &'a str,
    /// Curves, coloured in order.
    pub series: Vec<Series<'a>>,
    /// Horizontal reference lines.
    pub ref_lines: Vec<RefLine<'a>>,
}

/// Several named series against one shared x (usually time), in one or more panels stacked
/// above each other, each with its own y axis and legend.
#[derive(Debug, Clone)]
pub struct TimeSeriesPlot<'a> {
    /// Figure title.
    pub title: &'a str,
    /// x-axis description with unit, e.g. `"t (s)"`.
    pub x_label: &'a str,
    /// The shared x values, ascending.
    pub x: &'a [f64],
    /// Panels, top to bottom.
    pub panels: Vec<Panel<'a>>,
}

/// One named series of a [`TimelinePlot`]: (cycle index k, value).
#[derive(Debug, Clone, Copy)]
pub struct TimelineSeries<'a> {
    /// Legend text.
    pub label: &'a str,
    /// (k, value) pairs in k order.
    pub points: &'a [(f64, f64)],
}

/// A value per cycle (e.g. `response` in µs against cycle index k), with marked points
/// (e.g. deadline misses, drawn as red circles) and an optional threshold line.
#[derive(Debug, Clone)]
pub struct TimelinePlot<'a> {
    /// Figure title.
    pub title: &'a str,
    /// x-axis description, e.g. `"cycle k"`.
    pub x_label: &'a str,
    /// y-axis description with unit, e.g. `"response (µs)"`.
    pub y_label: &'a str,
    /// Curves.
    pub series: Vec<TimelineSeries<'a>>,
    /// Points to mark, (k, value).
    pub marks: &'a [(f64, f64)],
    /// Legend text of the marks.
    pub mark_label: &'a str,
    /// Threshold line (drawn red and dashed).
    pub threshold: Option<RefLine<'a>>,
    /// Logarithmic y axis (values ≤ 0 are then left out).
    pub log_y: bool,
}

/// Writes `plot` to `svg` and `png`.
pub fn time_series_plot(plot: &TimeSeriesPlot, svg: &Path, png: &Path) -> Result<(), PlotError> {
    let no_data = |what: &str| PlotError::NoData { title: plot.title.into(), what: what.into() };
    if plot.panels.is_empty() {
        return Err(no_data("no panels"));
    }
    let mut panels = Vec::with_capacity(plot.panels.len());
    for p in &plot.panels {
        let mut curves = Vec::with_capacity(p.series.len());
        for s in &p.series {
            if s.y.len() > plot.x.len() {
                let detail = format!("series {:?} has {} values for {} x values", s.label, s.y.len(), plot.x.len());
                return Err(PlotError::BadInput { title: plot.title.into(), detail });
            }
            let pts: Vec<(f64, f64)> = plot.x.iter().zip(s.y).map(|(&x, &y)| (x, y)).collect();
            curves.push(Curve::solid(s.label, finite(&pts, false), curves.len()));
        }
        let refs = p.ref_lines.iter().map(|r| (r.label.to_string(), r.y, REFERENCE)).collect();
        panels.push(PanelSpec { y_label: p.y_label.to_string(), curves, marks: None, refs, log_y: false });
    }
    let spec =
        XySpec { title: plot.title.to_string(), x_label: plot.x_label.to_string(), x_axis: XAxis::Linear, panels };
    spec.check()?;
    render(&spec, spec.height(), svg, png)
}

/// Writes an HdrHistogram-style percentile distribution of each curve to `svg` and `png`.
///
/// The x axis is 1/(1 − p) on a log axis, labelled with the percentile p (0 %, 50 %, 90 %,
/// 99 %, 99.9 %, …, up to the decade past the largest finite 1/(1 − p), at least 99 %); the
/// y axis is the latency in µs on a log axis. Each `.hgrm` row is one point; its
/// last row (p = 1, the maximum) is drawn at x = max(total count, last finite x), the rank the
/// maximum of n values has. `deadline_us` draws a red dashed line labelled with its value.
pub fn percentile_plot(
    title: &str,
    curves: &[(&str, &Hgrm)],
    deadline_us: Option<f64>,
    svg: &Path,
    png: &Path,
) -> Result<(), PlotError> {
    percentile_panels_plot(
        title,
        &[PercentilePanel { y_label: "latency (µs, log)", curves: curves.to_vec(), deadline_us }],
        svg,
        png,
    )
}

/// One panel of [`percentile_panels_plot`]: its curves and, if any, its deadline line.
#[derive(Debug, Clone)]
pub struct PercentilePanel<'a> {
    /// The y axis label.
    pub y_label: &'a str,
    /// (label, distribution) per curve.
    pub curves: Vec<(&'a str, &'a Hgrm)>,
    /// The dashed deadline line, µs; `None` for a measure that no deadline applies to.
    pub deadline_us: Option<f64>,
}

/// Percentile distributions in stacked panels over one percentile axis, each panel with its
/// own latency axis (log) and deadline line: measures of different kinds (a latency against
/// the deadline, a state's age that is one period by design) are not drawn on one axis. A
/// panel whose histograms are all empty is left out.
pub fn percentile_panels_plot(
    title: &str,
    panels: &[PercentilePanel<'_>],
    svg: &Path,
    png: &Path,
) -> Result<(), PlotError> {
    let mut specs = Vec::new();
    let mut x_max: f64 = 100.0;
    for p in panels {
        let mut out: Vec<Curve> = Vec::with_capacity(p.curves.len());
        let mut solid = 0;
        for (label, h) in &p.curves {
            let points = percentile_points(h);
            if points.is_empty() {
                continue;
            }
            let base = label.strip_suffix(CO_SUFFIX).and_then(|b| out.iter().find(|c| c.label == b && !c.dashed));
            match base {
                Some(b) => out.push(Curve { label: label.to_string(), points, color: b.color, dashed: true }),
                None => {
                    out.push(Curve::solid(label, points, solid));
                    solid += 1;
                }
            }
        }
        if out.is_empty() {
            continue;
        }
        x_max = out.iter().flat_map(|c| c.points.iter().map(|p| p.0)).fold(x_max, f64::max);
        let refs = p.deadline_us.map(|d| (format!("deadline {}", format_us(d)), d, ALERT)).into_iter().collect();
        specs.push(PanelSpec { y_label: p.y_label.into(), curves: out, marks: None, refs, log_y: true });
    }
    if specs.is_empty() {
        return Err(PlotError::NoData { title: title.into(), what: "every histogram is empty".into() });
    }
    let x_max = 10f64.powf(x_max.log10().ceil().max(2.0));
    let height = PANEL_FIGURE_HEIGHT_PX + EXTRA_PANEL_HEIGHT_PX * (specs.len() as u32 - 1);
    let spec = XySpec {
        title: title.to_string(),
        x_label: "percentile (x = 1/(1 − p), log)".into(),
        x_axis: XAxis::Percentile { max: x_max },
        panels: specs,
    };
    render(&spec, height, svg, png)
}

/// Writes `plot` to `svg` and `png`.
pub fn timeline_plot(plot: &TimelinePlot, svg: &Path, png: &Path) -> Result<(), PlotError> {
    let curves: Vec<Curve> =
        plot.series.iter().enumerate().map(|(i, s)| Curve::solid(s.label, finite(s.points, plot.log_y), i)).collect();
    let marks = Curve::solid(plot.mark_label, finite(plot.marks, plot.log_y), 0);
    let refs = plot.threshold.iter().map(|r| (r.label.to_string(), r.y, ALERT)).collect();
    let panel = PanelSpec { y_label: plot.y_label.to_string(), curves, marks: Some(marks), refs, log_y: plot.log_y };
    let spec = XySpec {
        title: plot.title.to_string(),
        x_label: plot.x_label.to_string(),
        x_axis: XAxis::Linear,
        panels: vec![panel],
    };
    spec.check()?;
    render(&spec, PANEL_FIGURE_HEIGHT_PX, svg, png)
}

/// The points of a percentile curve: (1/(1 − p), value µs), the maximum at the rank of the
/// last value; values ≤ 0 (not drawable on the log axis) are left out.
pub fn percentile_points(h: &Hgrm) -> Vec<(f64, f64)> {
    let mut pts: Vec<(f64, f64)> =
        h.rows.iter().filter(|r| r.quantile < 1.0).map(|r| (1.0 / (1.0 - r.quantile), r.value_us)).collect();
    if let Some(last) = h.rows.iter().rev().find(|r| r.quantile >= 1.0) {
        let x = pts.last().map_or(1.0, |p| p.0).max(h.total_count as f64).max(1.0);
        pts.push((x, last.value_us));
    }
    pts.retain(|&(x, y)| x.is_finite() && y.is_finite() && y > 0.0);
    pts
}

/// The label of the percentile axis at x = 1/(1 − p): `"99.9%"` for x = 1000.
pub fn percentile_label(x: f64) -> String {
    if x.is_nan() || x < 1.0 {
        return String::new();
    }
    let pct = 100.0 * (1.0 - 1.0 / x);
    let decimals = (x.log10().ceil() as i64 - 2).clamp(0, 9) as usize;
    format!("{pct:.decimals$}%")
}

/// A latency in µs as people read it: `"850 µs"`, `"10 ms"`, `"1.5 s"`.
pub fn format_us(us: f64) -> String {
    if us.abs() >= 1e6 {
        format!("{} s", format_number(us / 1e6))
    } else if us.abs() >= 1e3 {
        format!("{} ms", format_number(us / 1e3))
    } else {
        format!("{} µs", format_number(us))
    }
}

/// A number with at most 4 significant digits and no trailing zeros: `10`, `0.25`, `1234`.
pub fn format_number(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = v.abs().log10().floor() as i64;
    let decimals = (3 - digits).clamp(0, 9) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// `points` in order without the non-finite ones (and, for a log axis, without values ≤ 0).
fn finite(points: &[(f64, f64)], positive: bool) -> Vec<(f64, f64)> {
    points.iter().copied().filter(|&(x, y)| x.is_finite() && y.is_finite() && (!positive || y > 0.0)).collect()
}

/// Reduces `points` (in x order) to at most `max` points: the minimum and the maximum of
/// each of `max / 2` equal-count buckets, in their original order, so that spikes survive.
pub fn decimate(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max || max < 2 {
        return points.to_vec();
    }
    let buckets = max / 2;
    let mut out = Vec::with_capacity(2 * buckets);
    for b in 0..buckets {
        let chunk = &points[b * points.len() / buckets..(b + 1) * points.len() / buckets];
        let lo = chunk.iter().enumerate().min_by(|a, b| a.1 .1.total_cmp(&b.1 .1));
        let hi = chunk.iter().enumerate().max_by(|a, b| a.1 .1.total_cmp(&b.1 .1));
        if let (Some((i, &p)), Some((j, &q))) = (lo, hi) {
            match i.cmp(&j) {
                std::cmp::Ordering::Less => out.extend([p, q]),
                std::cmp::Ordering::Greater => out.extend([q, p]),
                std::cmp::Ordering::Equal => out.push(p),
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// The drawing, shared by the three kinds of figure.

struct Curve {
    label: String,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    dashed: bool,
}

impl Curve {
    /// The `i`-th solid curve of a panel, coloured from the palette.
    fn solid(label: &str, points: Vec<(f64, f64)>, i: usize) -> Self {
        Self { label: label.to_string(), points, color: PALETTE[i % PALETTE.len()], dashed: false }
    }
}

struct PanelSpec {
    y_label: String,
    curves: Vec<Curve>,
    /// Marked points, drawn as red circles.
    marks: Option<Curve>,
    /// (label, y, colour) of the dashed reference lines.
    refs: Vec<(String, f64, RGBColor)>,
    log_y: bool,
}

enum XAxis {
    Linear,
    /// 1/(1 − p) from 1 to `max`, log, labelled as percentiles.
    Percentile {
        max: f64,
    },
}

struct XySpec {
    title: String,
    x_label: String,
    x_axis: XAxis,
    panels: Vec<PanelSpec>,
}

type DrawResult = Result<(), String>;

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

impl XySpec {
    fn height(&self) -> u32 {
        PANEL_FIGURE_HEIGHT_PX + EXTRA_PANEL_HEIGHT_PX * (self.panels.len().max(1) as u32 - 1)
    }

    fn all_points(&self) -> impl Iterator<Item = &(f64, f64)> {
        self.panels.iter().flat_map(|p| p.curves.iter().chain(p.marks.as_ref()).flat_map(|c| c.points.iter()))
    }

    /// Fails when a panel has nothing at all to draw.
    fn check(&self) -> Result<(), PlotError> {
        for p in &self.panels {
            let n = p.curves.iter().chain(p.marks.as_ref()).map(|c| c.points.len()).sum::<usize>();
            if n == 0 {
                let what = format!("panel {:?} has no finite point", p.y_label);
                return Err(PlotError::NoData { title: self.title.clone(), what });
            }
        }
        Ok(())
    }

    fn x_range(&self) -> (f64, f64) {
        if let XAxis::Percentile { max } = self.x_axis {
            return (1.0, max);
        }
        let (lo, hi) =
            self.all_points().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
        pad_range(lo, hi, 0.0)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        root.fill(&WHITE).map_err(err)?;
        let body = root.titled(&self.title, (FONT_FAMILY, TITLE_PX).into_font().color(&BLACK)).map_err(err)?;
        let areas = body.split_evenly((self.panels.len(), 1));
        // one legend width for all panels, so that their x axes line up
        let mut legend_w = 0;
        for panel in &self.panels {
            legend_w = legend_w.max(legend_width(root, &legend_entries(panel))?);
        }
        for (panel, area) in self.panels.iter().zip(&areas) {
            self.draw_panel(panel, area, legend_w)?;
        }
        root.present().map_err(err)
    }

    fn draw_panel<DB: DrawingBackend>(
        &self,
        panel: &PanelSpec,
        area: &DrawingArea<DB, Shift>,
        legend_w: u32,
    ) -> DrawResult {
        let entries = legend_entries(panel);
        let (w, _) = area.dim_in_pixel();
        let (plot_area, legend_area) = area.split_horizontally(w.saturating_sub(legend_w));
        let (x0, x1) = self.x_range();
        let (y0, y1) = y_range(panel);
        let mut builder = ChartBuilder::on(&plot_area);
        builder.margin(12).margin_right(24).x_label_area_size(62).y_label_area_size(96);
        let top = match (&self.x_axis, panel.log_y) {
            (XAxis::Linear, false) => {
                let mut chart = builder.build_cartesian_2d(x0..x1, y0..y1).map_err(err)?;
                self.mesh(&mut chart, panel, |v| format_number(*v), |v| format_number(*v))?;
                draw_curves(&mut chart, panel, (x0, x1))?;
                chart.plotting_area().get_base_pixel().1
            }
            (XAxis::Linear, true) => {
                let mut chart = builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale()).map_err(err)?;
                self.mesh(&mut chart, panel, |v| format_number(*v), |v| format_number(*v))?;
                draw_curves(&mut chart, panel, (x0, x1))?;
                chart.plotting_area().get_base_pixel().1
            }
            (XAxis::Percentile { max }, _) => {
                let ticks: Vec<f64> = std::iter::once(1.0)
                    .chain(std::iter::once(2.0))
                    .chain((1..).map(|e| 10f64.powi(e)).take_while(|t| *t <= *max * 1.000_001))
                    .collect();
                let x_spec = (x0..x1).log_scale().with_key_points(ticks);
                let mut chart = builder.build_cartesian_2d(x_spec, (y0..y1).log_scale()).map_err(err)?;
                self.mesh(&mut chart, panel, |v| percentile_label(*v), |v| format_number(*v))?;
                draw_curves(&mut chart, panel, (x0, x1))?;
                chart.plotting_area().get_base_pixel().1
            }
        };
        let legend_top = top - legend_area.get_base_pixel().1 + 4;
        draw_legend(&legend_area, &entries, legend_top)
    }

    fn mesh<DB, X, Y>(
        &self,
        chart: &mut ChartContext<DB, Cartesian2d<X, Y>>,
        panel: &PanelSpec,
        x_fmt: impl Fn(&X::ValueType) -> String,
        y_fmt: impl Fn(&Y::ValueType) -> String,
    ) -> DrawResult
    where
        DB: DrawingBackend,
        X: Ranged + ValueFormatter<X::ValueType>,
        Y: Ranged + ValueFormatter<Y::ValueType>,
    {
        chart
            .configure_mesh()
            .x_desc(self.x_label.as_str())
            .y_desc(panel.y_label.as_str())
            .axis_desc_style((FONT_FAMILY, AXIS_DESC_PX))
            .label_style((FONT_FAMILY, TICK_PX))
            .x_labels(12)
            .y_labels(10)
            .bold_line_style(BLACK.mix(0.18))
            .light_line_style(BLACK.mix(0.06))
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt)
            .draw()
            .map_err(err)
    }
}

/// Room above the largest value on a log axis, as a factor.
const LOG_ROOM: f64 = 1.5;

/// The y range of a panel: its data and reference lines with 5 % room (log: from the decade
/// at or below the smallest value to [`LOG_ROOM`] times the largest).
fn y_range(panel: &PanelSpec) -> (f64, f64) {
    let ys = panel
        .curves
        .iter()
        .chain(panel.marks.as_ref())
        .flat_map(|c| c.points.iter().map(|p| p.1))
        .chain(panel.refs.iter().map(|r| r.1))
        .filter(|y| y.is_finite() && (!panel.log_y || *y > 0.0));
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| (lo.min(y), hi.max(y)));
    if panel.log_y {
        if !lo.is_finite() {
            return (1.0, 10.0);
        }
        let (lo, hi) = (10f64.powf(lo.log10().floor()), hi * LOG_ROOM);
        return (lo, if hi > lo * 10.0 { hi } else { lo * 10.0 });
    }
    pad_range(lo, hi, 0.05)
}

/// `[lo, hi]` widened by `frac` of its span on each side (±1 around a single value).
fn pad_range(lo: f64, hi: f64, frac: f64) -> (f64, f64) {
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        return (lo - 1.0, hi + 1.0);
    }
    let pad = (hi - lo) * frac;
    (lo - pad, hi + pad)
}

fn line_style(color: RGBColor) -> ShapeStyle {
    color.stroke_width(LINE_WIDTH_PX)
}

fn draw_curves<DB, X, Y>(
    chart: &mut ChartContext<DB, Cartesian2d<X, Y>>,
    panel: &PanelSpec,
    xr: (f64, f64),
) -> DrawResult
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for c in &panel.curves {
        let pts = decimate(&c.points, MAX_DRAWN_POINTS);
        if pts.len() == 1 {
            chart.draw_series(std::iter::once(Circle::new(pts[0], 3, c.color.filled()))).map_err(err)?;
        } else if c.dashed {
            chart.draw_series(DashedLineSeries::new(pts, 9, 5, line_style(c.color))).map_err(err)?;
        } else {
            chart.draw_series(LineSeries::new(pts, line_style(c.color))).map_err(err)?;
        }
    }
    for (_, y, color) in &panel.refs {
        let dashed = DashedLineSeries::new([(xr.0, *y), (xr.1, *y)], 10, 6, color.stroke_width(LINE_WIDTH_PX));
        chart.draw_series(dashed).map_err(err)?;
    }
    if let Some(m) = &panel.marks {
        let marks = decimate(&m.points, MAX_DRAWN_POINTS).into_iter().map(|p| Circle::new(p, 5, ALERT.stroke_width(2)));
        chart.draw_series(marks).map_err(err)?;
    }
    Ok(())
}

enum Swatch {
    Line(RGBColor),
    Dashed(RGBColor),
    Circle(RGBColor),
}

fn legend_entries(panel: &PanelSpec) -> Vec<(String, Swatch)> {
    let mut e: Vec<(String, Swatch)> = panel
        .curves
        .iter()
        .map(|c| (c.label.clone(), if c.dashed { Swatch::Dashed(c.color) } else { Swatch::Line(c.color) }))
        .collect();
    for (i, (label, _, c)) in panel.refs.iter().enumerate() {
        // a pair such as ±u_max shares one label and one legend entry
        if !panel.refs[..i].iter().any(|r| &r.0 == label) {
            e.push((label.clone(), Swatch::Dashed(*c)));
        }
    }
    if let Some(m) = &panel.marks {
        e.push((format!("{} ({})", m.label, m.points.len()), Swatch::Circle(ALERT)));
    }
    e
}

const SWATCH_PX: i32 = 34;

fn legend_width<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[(String, Swatch)],
) -> Result<u32, String> {
    let style = TextStyle::from((FONT_FAMILY, LEGEND_PX).into_font());
    let mut widest = 0;
    for (label, _) in entries {
        widest = widest.max(area.estimate_text_size(label, &style).map_err(err)?.0);
    }
    let widest = (f64::from(widest) * DRAWN_PER_MEASURED_WIDTH).ceil() as u32;
    Ok((widest + SWATCH_PX as u32 + 30).clamp(150, FIGURE_WIDTH_PX / 3))
}

fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[(String, Swatch)],
    top: i32,
) -> DrawResult {
    let text = (FONT_FAMILY, LEGEND_PX).into_font().color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
    let row_h = LEGEND_ROW_PX;
    for (i, (label, swatch)) in entries.iter().enumerate() {
        let y = top + row_h / 2 + i as i32 * row_h;
        let (x0, x1) = (4, 4 + SWATCH_PX);
        match swatch {
            Swatch::Line(c) => area.draw(&PathElement::new([(x0, y), (x1, y)], line_style(*c))),
            Swatch::Dashed(c) => {
                area.draw(&PathElement::new([(x0, y), (x0 + 12, y)], line_style(*c))).map_err(err)?;
                area.draw(&PathElement::new([(x0 + 20, y), (x1, y)], line_style(*c)))
            }
            Swatch::Circle(c) => area.draw(&Circle::new(((x0 + x1) / 2, y), 5, c.stroke_width(2))),
        }
        .map_err(err)?;
        area.draw(&Text::new(label.as_str(), (x1 + 10, y), text.clone())).map_err(err)?;
    }
    Ok(())
}

fn render(spec: &XySpec, height: u32, svg: &Path, png: &Path) -> Result<(), PlotError> {
    output::prepare_fonts()?;
    let size = (FIGURE_WIDTH_PX, height);
    output::write_figure(&spec.title, size, svg, png, |doc| {
        spec.draw(&SVGBackend::with_string(doc, size).into_drawing_area())
    })
}

/// Escapes `& < > " '` for XML text and attributes.
pub fn xml_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_labels_name_the_percentile_of_each_decade() {
        let labels: Vec<String> = [1.0, 2.0, 10.0, 100.0, 1e3, 1e4, 1e5].iter().map(|&x| percentile_label(x)).collect();
        assert_eq!(labels, ["0%", "50%", "90%", "99%", "99.9%", "99.99%", "99.999%"]);
    }

    #[test]
    fn decimation_keeps_the_extremes_of_every_bucket() {
        let mut pts: Vec<(f64, f64)> = (0..100_000).map(|k| (k as f64, (k % 7) as f64)).collect();
        pts[54_321].1 = 1e6; // a spike must survive
        let d = decimate(&pts, 1000);
        assert!(d.len() <= 1000);
        assert!(d.iter().any(|p| p.1 == 1e6));
        assert!(d.windows(2).all(|w| w[0].0 <= w[1].0), "order kept");
    }

    #[test]
    fn embedded_font_covers_every_character_the_figures_use() {
        let font = ttf_parser::Face::parse(FONT_TTF, 0).expect("embedded font parses");
        for c in "µ±−ẑ₁₂ΔzuABCxyz0123456789%().,:/|–·≥ ".chars() {
            assert!(font.glyph_index(c).is_some_and(|g| g.0 != 0), "no glyph for {c:?}");
        }
    }
}
