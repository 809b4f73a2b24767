//! Small multiples: one small panel per item (e.g. the tracking error r of each fin), all on
//! the same x and y ranges, the item named in each panel, drawn with plotters.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::draw::{err, pad_range};
use super::output::{self, FONT_FAMILY};
use super::{decimate, format_number, PlotError, RefLine, FIGURE_WIDTH_PX, MAX_DRAWN_POINTS, PALETTE, REFERENCE};

/// Most panels side by side.
pub const MAX_SMALL_MULTIPLE_COLUMNS: usize = 4;
/// Height of one row of panels, px.
pub const SMALL_PANEL_HEIGHT_PX: u32 = 250;
/// Height of the title and the legend strip above the panels, px.
const HEAD_HEIGHT_PX: u32 = 100;
const TITLE_PX: f64 = 26.0;
const CAPTION_PX: f64 = 17.0;
const TICK_PX: f64 = 13.0;
const AXIS_DESC_PX: f64 = 16.0;
const LEGEND_PX: f64 = 15.5;

/// One panel of a [`SmallMultiplesPlot`]: `y[i]` at `x[i]`; non-finite values are left out.
#[derive(Debug, Clone, Copy)]
pub struct SmallPanel<'a> {
    /// What the panel shows, drawn above it (`"fin 3"`).
    pub caption: &'a str,
    /// x values, ascending.
    pub x: &'a [f64],
    /// y values, as many as `x`.
    pub y: &'a [f64],
}

/// The same quantity for several items, one small panel each, in a grid of at most
/// [`MAX_SMALL_MULTIPLE_COLUMNS`] columns, row by row. Every panel has the same x and y
/// range (tick labels on the left column and the bottom row only), so panels compare at a
/// glance.
#[derive(Debug, Clone)]
pub struct SmallMultiplesPlot<'a> {
    /// Figure title.
    pub title: &'a str,
    /// x-axis description with unit (bottom row).
    pub x_label: &'a str,
    /// y-axis description with unit (left column).
    pub y_label: &'a str,
    /// Legend text of the curve.
    pub series_label: &'a str,
    /// The panels, in reading order.
    pub panels: Vec<SmallPanel<'a>>,
    /// Horizontal reference lines drawn dashed in every panel (a pair sharing a label is one
    /// legend entry).
    pub ref_lines: Vec<RefLine<'a>>,
}

impl SmallMultiplesPlot<'_> {
    /// (rows, columns) of the grid.
    pub fn grid(&self) -> (usize, usize) {
        let n = self.panels.len().max(1);
        let cols = ((n as f64).sqrt().ceil() as usize).clamp(1, MAX_SMALL_MULTIPLE_COLUMNS);
        (n.div_ceil(cols), cols)
    }

    fn points(&self, p: &SmallPanel<'_>) -> Vec<(f64, f64)> {
        p.x.iter().zip(p.y).map(|(&x, &y)| (x, y)).filter(|(x, y)| x.is_finite() && y.is_finite()).collect()
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        panels: &[Vec<(f64, f64)>],
    ) -> Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let body = root.titled(self.title, (FONT_FAMILY, TITLE_PX).into_font().color(&BLACK)).map_err(err)?;
        let head = i32::try_from(HEAD_HEIGHT_PX).unwrap_or(100) - 50;
        let (legend, grid_area) = body.split_vertically(head);
        self.draw_legend(&legend)?;
        let all = || panels.iter().flatten();
        let (x0, x1) = all().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
        let (x0, x1) = pad_range(x0, x1, 0.0);
        let ys = all().map(|p| p.1).chain(self.ref_lines.iter().map(|r| r.y));
        let (y0, y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| (lo.min(y), hi.max(y)));
        let (y0, y1) = pad_range(y0, y1, 0.05);
        let (rows, cols) = self.grid();
        let areas = grid_area.split_evenly((rows, cols));
        for (i, ((panel, points), area)) in self.panels.iter().zip(panels).zip(&areas).enumerate() {
            let (row, col) = (i / cols, i % cols);
            // the bottom panel of each column carries the x labels (the last row may be short)
            let bottom = row == rows - 1 || i + cols >= self.panels.len();
            let left = col == 0;
            let mut chart = ChartBuilder::on(area)
                .caption(panel.caption, (FONT_FAMILY, CAPTION_PX).into_font().color(&BLACK))
                .margin(8)
                .margin_right(16)
                .x_label_area_size(44)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(err)?;
            let blank = |_: &f64| String::new();
            let number = |v: &f64| format_number(*v);
            let x_fmt: &dyn Fn(&f64) -> String = if bottom { &number } else { &blank };
            let y_fmt: &dyn Fn(&f64) -> String = if left { &number } else { &blank };
            chart
                .configure_mesh()
                .x_desc(if bottom { self.x_label } else { "" })
                .y_desc(if left { self.y_label } else { "" })
                .axis_desc_style((FONT_FAMILY, AXIS_DESC_PX))
                .label_style((FONT_FAMILY, TICK_PX))
                .x_labels(6)
                .y_labels(5)
                .bold_line_style(BLACK.mix(0.18))
                .light_line_style(BLACK.mix(0.0))
                .x_label_formatter(x_fmt)
                .y_label_formatter(y_fmt)
                .draw()
                .map_err(err)?;
            for r in &self.ref_lines {
                let line = DashedLineSeries::new([(x0, r.y), (x1, r.y)], 8, 5, REFERENCE.stroke_width(1));
                chart.draw_series(line).map_err(err)?;
            }
            let pts = decimate(points, MAX_DRAWN_POINTS);
            chart.draw_series(LineSeries::new(pts, PALETTE[0].stroke_width(2))).map_err(err)?;
        }
        root.present().map_err(err)
    }

    /// One legend row: the curve, then each distinct reference line.
    fn draw_legend<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let text = (FONT_FAMILY, LEGEND_PX).into_font().color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
        let style = TextStyle::from((FONT_FAMILY, LEGEND_PX).into_font());
        let y = 20;
        let mut x = 80;
        let mut entries = vec![(self.series_label, false)];
        for (i, r) in self.ref_lines.iter().enumerate() {
            if !self.ref_lines[..i].iter().any(|q| q.label == r.label) {
                entries.push((r.label, true));
            }
        }
        for (label, dashed) in entries {
            if dashed {
                area.draw(&PathElement::new([(x, y), (x + 12, y)], REFERENCE.stroke_width(2))).map_err(err)?;
                area.draw(&PathElement::new([(x + 20, y), (x + 32, y)], REFERENCE.stroke_width(2))).map_err(err)?;
            } else {
                area.draw(&PathElement::new([(x, y), (x + 32, y)], PALETTE[0].stroke_width(2))).map_err(err)?;
            }
            area.draw(&Text::new(label, (x + 42, y), text.clone())).map_err(err)?;
            let w = area.estimate_text_size(label, &style).map_err(err)?.0;
            x += 42 + (f64::from(w) * super::draw::DRAWN_PER_MEASURED_WIDTH) as i32 + 40;
        }
        Ok(())
    }
}

/// Writes `plot` to `svg` and `png`.
pub fn small_multiples_plot(plot: &SmallMultiplesPlot<'_>, svg: &Path, png: &Path) -> Result<(), PlotError> {
    if plot.panels.is_empty() {
        return Err(PlotError::NoData { title: plot.title.into(), what: "no panels".into() });
    }
    let mut panels = Vec::with_capacity(plot.panels.len());
    for p in &plot.panels {
        if p.x.len() != p.y.len() {
            let detail = format!("panel {:?} has {} y values for {} x values", p.caption, p.y.len(), p.x.len());
            return Err(PlotError::BadInput { title: plot.title.into(), detail });
        }
        let pts = plot.points(p);
        if pts.is_empty() {
            let what = format!("panel {:?} has no finite point", p.caption);
            return Err(PlotError::NoData { title: plot.title.into(), what });
        }
        panels.push(pts);
    }
    output::prepare_fonts()?;
    let (rows, _) = plot.grid();
    let size = (FIGURE_WIDTH_PX, HEAD_HEIGHT_PX + SMALL_PANEL_HEIGHT_PX * rows as u32);
    output::write_figure(plot.title, size, svg, png, |doc| {
        plot.draw(&SVGBackend::with_string(doc, size).into_drawing_area(), &panels)
    })
}
