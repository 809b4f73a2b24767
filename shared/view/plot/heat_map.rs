//! A heat map: rows of coloured cells against a shared x (e.g. z of each fin against time,
//! the travelling wave), on the diverging [`wave_color`] scale, with its colour bar; drawn with
//! plotters.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::draw::{err, pad_range};
use super::output::{self, FONT_FAMILY};
use super::{format_number, PlotError, FIGURE_WIDTH_PX};

/// The colour scale's stops, from −bound through 0 to +bound: blue, near-white, red
/// (ColorBrewer RdBu's ends), so the sign of a value reads off its hue.
pub const WAVE_COLOR_STOPS: [RGBColor; 3] =
    [RGBColor(0x21, 0x66, 0xac), RGBColor(0xf7, 0xf7, 0xf7), RGBColor(0xb2, 0x18, 0x2b)];
/// A cell without a finite value (no measured cycle in it).
pub const NO_DATA_COLOR: RGBColor = RGBColor(0xbd, 0xbd, 0xbd);
/// Most cells per row: longer rows are averaged into this many bins.
pub const MAX_HEAT_COLUMNS: usize = 250;
/// Height of one row of cells, px (between the limits below).
const ROW_PX: u32 = 36;
const MIN_HEIGHT_PX: u32 = 420;
const MAX_HEIGHT_PX: u32 = 1400;
/// Title, margins and the x-axis labels, px.
const FRAME_PX: u32 = 170;
/// Width of the colour bar's strip, px.
const COLOR_BAR_STRIP_PX: u32 = 180;
/// Steps drawn in the colour bar.
const COLOR_BAR_STEPS: usize = 128;
const TITLE_PX: f64 = 26.0;
const AXIS_DESC_PX: f64 = 19.0;
const TICK_PX: f64 = 15.5;

/// The colour of `v` on the diverging scale over ±`bound` ([`WAVE_COLOR_STOPS`], linear
/// between them, plotters' `DerivedColorMap`); values beyond ±bound take the end colours,
/// a non-finite value or bound gives [`NO_DATA_COLOR`].
pub fn wave_color(v: f64, bound: f64) -> RGBColor {
    static MAP: OnceLock<DerivedColorMap<RGBColor>> = OnceLock::new();
    if !v.is_finite() || !bound.is_finite() || bound <= 0.0 {
        return NO_DATA_COLOR;
    }
    MAP.get_or_init(|| DerivedColorMap::new(&WAVE_COLOR_STOPS)).get_color_normalized(v, -bound, bound)
}

/// One cell: the value over `[x0, x1)`; NaN when it has no data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeatCell {
    /// Left edge, x unit.
    pub x0: f64,
    /// Right edge, x unit.
    pub x1: f64,
    /// The value (the mean of the finite samples in the cell), or NaN.
    pub value: f64,
}

impl HeatCell {
    /// Bins samples `y[i]` at `x[i]` (ascending, one per `x_step`) into at most `max_cells`
    /// cells of equal sample count; each cell spans its samples' x to the last one's
    /// x + `x_step`, and holds the mean of its finite values (NaN if none).
    pub fn binned(x: &[f64], y: &[f64], x_step: f64, max_cells: usize) -> Vec<HeatCell> {
        let n = x.len().min(y.len());
        let cells = n.min(max_cells.max(1));
        (0..cells)
            .map(|c| {
                let (a, b) = (c * n / cells, (c + 1) * n / cells);
                let finite: Vec<f64> = y[a..b].iter().copied().filter(|v| v.is_finite()).collect();
                let value = if finite.is_empty() { f64::NAN } else { finite.iter().sum::<f64>() / finite.len() as f64 };
                HeatCell { x0: x[a], x1: x[b - 1] + x_step, value }
            })
            .collect()
    }
}

/// One row of a [`HeatMapPlot`].
#[derive(Debug, Clone)]
pub struct HeatRow<'a> {
    /// The row's tick label (`"3"` for fin 3).
    pub label: String,
    /// The cells, in x order.
    pub cells: &'a [HeatCell],
}

/// Rows of cells over one x axis, top to bottom, coloured by [`wave_color`] over ±the largest
/// |value| of all cells, with a colour bar naming the value and its unit.
#[derive(Debug, Clone)]
pub struct HeatMapPlot<'a> {
    /// Figure title.
    pub title: &'a str,
    /// x-axis description with unit, e.g. `"t (s)"`.
    pub x_label: &'a str,
    /// y-axis (rows) description, e.g. `"fin"`.
    pub y_label: &'a str,
    /// The colour bar's description with unit, e.g. `"z (mm)"`.
    pub value_label: &'a str,
    /// Rows, top to bottom.
    pub rows: Vec<HeatRow<'a>>,
}

impl HeatMapPlot<'_> {
    /// The colour scale's bound: the largest finite |value| (1 if there is none but 0).
    pub fn bound(&self) -> f64 {
        let m = self.cells().map(|c| c.value).filter(|v| v.is_finite()).fold(0.0f64, |m, v| m.max(v.abs()));
        if m > 0.0 {
            m
        } else {
            1.0
        }
    }

    fn cells(&self) -> impl Iterator<Item = &HeatCell> {
        self.rows.iter().flat_map(|r| r.cells.iter())
    }

    fn height(&self) -> u32 {
        (FRAME_PX + ROW_PX * self.rows.len() as u32).clamp(MIN_HEIGHT_PX, MAX_HEIGHT_PX)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let body = root.titled(self.title, (FONT_FAMILY, TITLE_PX).into_font().color(&BLACK)).map_err(err)?;
        let (w, _) = body.dim_in_pixel();
        let (map_area, bar_area) = body.split_horizontally(w.saturating_sub(COLOR_BAR_STRIP_PX));
        let bound = self.bound();
        let (x0, x1) =
            self.cells().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), c| (lo.min(c.x0), hi.max(c.x1)));
        let (x0, x1) = pad_range(x0, x1, 0.0);
        let n = self.rows.len();
        // row i (top = 0) is centred on y = n − 1 − i
        let y_of = |i: usize| (n - 1 - i) as f64;
        let mut chart = ChartBuilder::on(&map_area)
            .margin(12)
            .margin_right(16)
            .x_label_area_size(62)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, -0.5..n as f64 - 0.5)
            .map_err(err)?;
        // plotters puts a tick on every integer for up to 24 rows (fewer, on round numbers, above)
        let row_label = |y: &f64| {
            let i = n as f64 - 1.0 - y.round();
            if (y - y.round()).abs() < 1e-6 && i >= 0.0 && (i as usize) < n {
                self.rows[i as usize].label.clone()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .axis_desc_style((FONT_FAMILY, AXIS_DESC_PX))
            .label_style((FONT_FAMILY, TICK_PX))
            .x_labels(12)
            .y_labels(n.min(24))
            .x_label_formatter(&|v| format_number(*v))
            .y_label_formatter(&row_label)
            .draw()
            .map_err(err)?;
        for (i, row) in self.rows.iter().enumerate() {
            let y = y_of(i);
            let cells = row
                .cells
                .iter()
                .map(|c| Rectangle::new([(c.x0, y - 0.5), (c.x1, y + 0.5)], wave_color(c.value, bound).filled()));
            chart.draw_series(cells).map_err(err)?;
        }
        self.draw_color_bar(&bar_area, bound)?;
        root.present().map_err(err)
    }

    /// The colour bar: the scale from −bound to +bound, labelled with the value's unit.
    fn draw_color_bar<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>, bound: f64) -> Result<(), String> {
        let mut bar = ChartBuilder::on(area)
            .margin(12)
            .margin_left(0)
            .margin_right(60)
            .x_label_area_size(62)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..1.0, -bound..bound)
            .map_err(err)?;
        bar.configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_desc(self.value_label)
            .axis_desc_style((FONT_FAMILY, AXIS_DESC_PX))
            .label_style((FONT_FAMILY, TICK_PX))
            .y_labels(9)
            .y_label_formatter(&|v| format_number(*v))
            .draw()
            .map_err(err)?;
        let step = 2.0 * bound / COLOR_BAR_STEPS as f64;
        let steps = (0..COLOR_BAR_STEPS).map(|s| {
            let lo = -bound + s as f64 * step;
            Rectangle::new([(0.0, lo), (1.0, lo + step)], wave_color(lo + step / 2.0, bound).filled())
        });
        bar.draw_series(steps).map_err(err)?;
        Ok(())
    }
}

/// Writes `plot` to `svg` and `png`.
pub fn heat_map_plot(plot: &HeatMapPlot<'_>, svg: &Path, png: &Path) -> Result<(), PlotError> {
    if plot.rows.is_empty() || plot.rows.iter().all(|r| r.cells.is_empty()) {
        return Err(PlotError::NoData { title: plot.title.into(), what: "no cells".into() });
    }
    output::prepare_fonts()?;
    let size = (FIGURE_WIDTH_PX, plot.height());
    output::write_figure(plot.title, size, svg, png, |doc| {
        plot.draw(&SVGBackend::with_string(doc, size).into_drawing_area())
    })
}
