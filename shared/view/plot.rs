//! Figures (DESIGN.md §7): time-series panels, HdrHistogram percentile distributions,
//! per-cycle timelines, small multiples (one panel per fin) and heat maps (fin × time), each written as an SVG and a PNG that look the same and show readable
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
//! use finstack_view::plot::{time_series_plot, Panel, RefLine, Series, TimeSeriesPlot};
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
//! # Ok::<(), finstack_view::plot::PlotError>(())
//! ```

use std::path::{Path, PathBuf};

use plotters::style::RGBColor;

use finstack_rt::latency::Hgrm;

mod draw;
mod format;
mod heat_map;
mod output;
mod small_multiples;

use draw::{render, Curve, PanelSpec, XAxis, XySpec};
pub use format::{format_number, format_us, percentile_label, xml_escape};
pub use heat_map::{
    heat_map_plot, wave_color, HeatCell, HeatMapPlot, HeatRow, MAX_HEAT_COLUMNS, NO_DATA_COLOR, WAVE_COLOR_STOPS,
};
pub use small_multiples::{
    small_multiples_plot, SmallMultiplesPlot, SmallPanel, MAX_SMALL_MULTIPLE_COLUMNS, SMALL_PANEL_HEIGHT_PX,
};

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
    /// Points to mark, (k, value), in groups of their own legend text: the first group red
    /// (the alert colour), the next ones in muted colours.
    pub marks: Vec<TimelineMarks<'a>>,
    /// Threshold line (drawn red and dashed).
    pub threshold: Option<RefLine<'a>>,
    /// Logarithmic y axis (values ≤ 0 are then left out).
    pub log_y: bool,
}

/// One group of marked points of a [`TimelinePlot`].
#[derive(Debug, Clone, Copy)]
pub struct TimelineMarks<'a> {
    /// Legend text (the count is added).
    pub label: &'a str,
    /// (k, value).
    pub points: &'a [(f64, f64)],
}

/// Colours of the second and later mark groups (the first is [`ALERT`]).
const MUTED_MARKS: [RGBColor; 2] = [RGBColor(0x7f, 0x7f, 0x7f), RGBColor(0x94, 0x67, 0xbd)];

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
        panels.push(PanelSpec { y_label: p.y_label.to_string(), curves, marks: Vec::new(), refs, log_y: false });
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
        specs.push(PanelSpec { y_label: p.y_label.into(), curves: out, marks: Vec::new(), refs, log_y: true });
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
    let marks = plot
        .marks
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let color = if i == 0 { ALERT } else { MUTED_MARKS[(i - 1) % MUTED_MARKS.len()] };
            Curve { label: m.label.to_string(), points: finite(m.points, plot.log_y), color, dashed: false }
        })
        .collect();
    let refs = plot.threshold.iter().map(|r| (r.label.to_string(), r.y, ALERT)).collect();
    let panel = PanelSpec { y_label: plot.y_label.to_string(), curves, marks, refs, log_y: plot.log_y };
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_extremes_of_every_bucket() {
        let mut pts: Vec<(f64, f64)> = (0..100_000).map(|k| (k as f64, (k % 7) as f64)).collect();
        pts[54_321].1 = 1e6; // a spike must survive
        let d = decimate(&pts, 1000);
        assert!(d.len() <= 1000);
        assert!(d.iter().any(|p| p.1 == 1e6));
        assert!(d.windows(2).all(|w| w[0].0 <= w[1].0), "order kept");
    }
}
