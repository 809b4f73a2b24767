//! The drawing shared by the three kinds of figure: stacked panels of curves, reference lines
//! and marks, each with its axes and a legend beside it, drawn with plotters.

use std::path::Path;

use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::output::{self, FONT_FAMILY};
use super::{
    decimate, format_number, percentile_label, PlotError, EXTRA_PANEL_HEIGHT_PX, FIGURE_WIDTH_PX, MAX_DRAWN_POINTS,
    PALETTE, PANEL_FIGURE_HEIGHT_PX,
};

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
pub(super) const DRAWN_PER_MEASURED_WIDTH: f64 = 2384.0 / 2048.0;
const LINE_WIDTH_PX: u32 = 2;

pub(super) struct Curve {
    pub(super) label: String,
    pub(super) points: Vec<(f64, f64)>,
    pub(super) color: RGBColor,
    pub(super) dashed: bool,
}

impl Curve {
    /// The `i`-th solid curve of a panel, coloured from the palette.
    pub(super) fn solid(label: &str, points: Vec<(f64, f64)>, i: usize) -> Self {
        Self { label: label.to_string(), points, color: PALETTE[i % PALETTE.len()], dashed: false }
    }
}

pub(super) struct PanelSpec {
    pub(super) y_label: String,
    pub(super) curves: Vec<Curve>,
    /// Groups of marked points, drawn as circles in each group's colour.
    pub(super) marks: Vec<Curve>,
    /// (label, y, colour) of the dashed reference lines.
    pub(super) refs: Vec<(String, f64, RGBColor)>,
    pub(super) log_y: bool,
}

pub(super) enum XAxis {
    Linear,
    /// 1/(1 − p) from 1 to `max`, log, labelled as percentiles.
    Percentile {
        max: f64,
    },
}

pub(super) struct XySpec {
    pub(super) title: String,
    pub(super) x_label: String,
    pub(super) x_axis: XAxis,
    pub(super) panels: Vec<PanelSpec>,
}

type DrawResult = Result<(), String>;

pub(super) fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

impl XySpec {
    pub(super) fn height(&self) -> u32 {
        PANEL_FIGURE_HEIGHT_PX + EXTRA_PANEL_HEIGHT_PX * (self.panels.len().max(1) as u32 - 1)
    }

    fn all_points(&self) -> impl Iterator<Item = &(f64, f64)> {
        self.panels.iter().flat_map(|p| p.curves.iter().chain(&p.marks).flat_map(|c| c.points.iter()))
    }

    /// Fails when a panel has nothing at all to draw.
    pub(super) fn check(&self) -> Result<(), PlotError> {
        for p in &self.panels {
            let n = p.curves.iter().chain(&p.marks).map(|c| c.points.len()).sum::<usize>();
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
        .chain(&panel.marks)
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
pub(super) fn pad_range(lo: f64, hi: f64, frac: f64) -> (f64, f64) {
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
    for m in &panel.marks {
        let marks =
            decimate(&m.points, MAX_DRAWN_POINTS).into_iter().map(|p| Circle::new(p, 5, m.color.stroke_width(2)));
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
    for m in &panel.marks {
        e.push((format!("{} ({})", m.label, m.points.len()), Swatch::Circle(m.color)));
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

pub(super) fn render(spec: &XySpec, height: u32, svg: &Path, png: &Path) -> Result<(), PlotError> {
    output::prepare_fonts()?;
    let size = (FIGURE_WIDTH_PX, height);
    output::write_figure(&spec.title, size, svg, png, |doc| {
        spec.draw(&SVGBackend::with_string(doc, size).into_drawing_area())
    })
}
