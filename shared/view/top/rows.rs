//! The several-fin view: one row per fin (mode, r, response p99, misses and a sparkline of
//! r), beside it the travelling wave as a fin × time heat map of z (one coloured cell per
//! [`HEAT_COLUMN_NS`]), the colour scale below, and, when the terminal has room, the detail
//! panel of one fin. Twelve fins fit an 80 × 24 terminal.

use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Paragraph, Sparkline};
use ratatui::Frame;

use super::model::{FinView, Mode, TopState, HISTORY_STEP_NS};
use super::panel::{mode_color, render_fin, sparkline_levels, PANEL_HEIGHT, SPARK_BARS, SPARK_SCALE};
use crate::plot::wave_color;

/// Release time covered by one heat-map cell and one sparkline column of a fin row: 250 ms in
/// ns (5 sparkline points of [`HISTORY_STEP_NS`]).
pub const HEAT_COLUMN_NS: u64 = 250_000_000;
/// History points per heat-map cell.
const STEPS_PER_COLUMN: u64 = HEAT_COLUMN_NS / HISTORY_STEP_NS;
/// Share of the width the heat map takes, percent.
const HEAT_WIDTH_PERCENT: u16 = 40;
/// Swatches of the colour scale's legend.
const LEGEND_SWATCHES: usize = 9;
/// The column headers of a fin row, and the width of its figures before the sparkline.
const ROW_HEADER: &str = "fin mode       r mm p99 µs miss";
const ROW_FIGURES_WIDTH: u16 = 32;

/// The fin whose detail panel is shown below the rows: the first that is not running
/// (holding, stale, waiting, ended), else the first.
pub fn focus_fin(state: &TopState) -> &FinView {
    let fins = state.fins();
    fins.iter().find(|f| f.mode() != Mode::Run).unwrap_or(&fins[0])
}

/// Draws the several-fin view in `area` (below the header line).
pub(super) fn render_rows(frame: &mut Frame, area: Rect, state: &TopState) {
    let n = state.fins().len() as u16;
    let blocks_height = n + 3; // two borders and the column headers
    let [blocks, legend, rest] =
        Layout::vertical([Constraint::Length(blocks_height), Constraint::Length(1), Constraint::Min(0)]).areas(area);
    let [table, heat] =
        Layout::horizontal([Constraint::Min(0), Constraint::Percentage(HEAT_WIDTH_PERCENT)]).areas(blocks);
    render_table(frame, table, state);
    let bound = render_heat_map(frame.buffer_mut(), heat, state);
    render_legend(frame, legend, bound);
    if rest.height >= PANEL_HEIGHT {
        let [panel, _] = Layout::vertical([Constraint::Length(PANEL_HEIGHT), Constraint::Min(0)]).areas(rest);
        render_fin(frame, panel, focus_fin(state));
    }
}

fn render_table(frame: &mut Frame, area: Rect, state: &TopState) {
    let block = Block::bordered().title(" fins ");
    let inner = block.inner(area);
    frame.render_widget(block, area);
    let spark_width = inner.width.saturating_sub(ROW_FIGURES_WIDTH);
    let span_s = f64::from(spark_width) * HEAT_COLUMN_NS as f64 / 1e9;
    let header = format!("{ROW_HEADER}  r, last {span_s:.1} s");
    let mut rows = Layout::vertical(vec![Constraint::Length(1); usize::from(inner.height)]).split(inner).to_vec();
    if rows.is_empty() {
        return;
    }
    frame.render_widget(Paragraph::new(header).style(Style::new().add_modifier(Modifier::DIM)), rows.remove(0));
    for (fin, row) in state.fins().iter().zip(rows) {
        let [figures, spark] =
            Layout::horizontal([Constraint::Length(ROW_FIGURES_WIDTH), Constraint::Min(0)]).areas(row);
        frame.render_widget(Paragraph::new(row_line(fin)), figures);
        let levels = sparkline_levels(r_columns(fin, usize::from(spark.width)));
        let line =
            Sparkline::default().data(&levels).max(SPARK_SCALE).bar_set(SPARK_BARS).style(Style::new().fg(Color::Cyan));
        frame.render_widget(line, spark);
    }
}

/// `fin mode r p99 misses` of one row.
fn row_line(fin: &FinView) -> Line<'static> {
    let mode = fin.mode();
    let last = fin.last();
    let r = last.map_or("–".into(), |s| format!("{:.2}", s.r_mm));
    let p99 = fin.last_second().response;
    let p99 = if p99.count == 0 { "–".into() } else { format!("{:.0}", p99.p99 as f64 / 1e3) };
    let misses = last.map_or("–".into(), |s| s.misses.to_string());
    Line::from(vec![
        Span::raw(format!("{:>3} ", fin.fin_id())),
        Span::styled(format!("{:<7}", mode.label()), Style::new().fg(mode_color(mode))),
        Span::raw(format!("{r:>8} {p99:>6} {misses:>4} ")),
    ])
}

/// The newest `width` sparkline columns of r: each the value of largest magnitude among
/// [`STEPS_PER_COLUMN`] consecutive points, oldest first.
fn r_columns(fin: &FinView, width: usize) -> Vec<f64> {
    let per = STEPS_PER_COLUMN as usize;
    let h = fin.r_history_mm();
    let take = h.len().min(width * per);
    let newest: Vec<f64> = h.iter().skip(h.len() - take).copied().collect();
    // group from the newest backwards so that the last column is always full
    let mut columns: Vec<f64> = newest
        .rchunks(per)
        .map(|c| c.iter().copied().fold(0.0f64, |p, v| if v.abs() > p.abs() || !p.is_finite() { v } else { p }))
        .collect();
    columns.reverse();
    columns
}

/// The heat map's cells: `z[fin][column]` over the newest `columns` columns ending at the
/// clock of `state`, the mean z of each fin's points in the column (`None`: no telemetry).
pub fn heat_cells(state: &TopState, columns: usize) -> Vec<Vec<Option<f64>>> {
    let end_step = state.now_ns() / HISTORY_STEP_NS + 1;
    let start = |c: usize| end_step.saturating_sub((columns - c) as u64 * STEPS_PER_COLUMN);
    state.fins().iter().map(|f| (0..columns).map(|c| f.mean_z_mm(start(c), start(c + 1))).collect()).collect()
}

/// Draws the heat map into `area` and returns the colour scale's bound (the largest |z|
/// shown, mm).
fn render_heat_map(buf: &mut Buffer, area: Rect, state: &TopState) -> f64 {
    let block = Block::bordered().title(" z (mm) · fin × time ");
    let inner = block.inner(area);
    ratatui::widgets::Widget::render(block, area, buf);
    if inner.height == 0 || inner.width == 0 {
        return 0.0;
    }
    let columns = usize::from(inner.width);
    let cells = heat_cells(state, columns);
    let bound = cells.iter().flatten().flatten().fold(0.0f64, |m, z| m.max(z.abs()));
    let bound = if bound > 0.0 { bound } else { 1.0 };
    let span_s = columns as f64 * HEAT_COLUMN_NS as f64 / 1e9;
    let axis = format!("−{span_s:.1} s");
    let axis = format!("{axis}{:>w$}", "now", w = columns.saturating_sub(axis.chars().count()));
    buf.set_stringn(inner.x, inner.y, axis, columns, Style::new().add_modifier(Modifier::DIM));
    for (i, row) in cells.iter().enumerate() {
        let y = inner.y + 1 + i as u16;
        if y >= inner.bottom() {
            break;
        }
        for (c, z) in row.iter().enumerate() {
            let cell = &mut buf[(inner.x + c as u16, y)];
            match z {
                Some(z) => {
                    cell.set_symbol(" ").set_bg(rgb(wave_color(*z, bound)));
                }
                None => {
                    cell.set_symbol("·").set_style(Style::new().fg(Color::DarkGray));
                }
            }
        }
    }
    bound
}

fn rgb(c: plotters::style::RGBColor) -> Color {
    Color::Rgb(c.0, c.1, c.2)
}

/// The colour scale: swatches from −bound to +bound and what a column is.
fn render_legend(frame: &mut Frame, area: Rect, bound: f64) {
    let mut spans = vec![Span::raw(format!(" z {:+.1} ", -bound))];
    for s in 0..LEGEND_SWATCHES {
        let v = -bound + 2.0 * bound * s as f64 / (LEGEND_SWATCHES - 1) as f64;
        spans.push(Span::styled("  ", Style::new().bg(rgb(wave_color(v, bound)))));
    }
    let column_ms = HEAT_COLUMN_NS / 1_000_000;
    spans.push(Span::raw(format!(" {bound:+.1} mm   1 column = {column_ms} ms   · no data")));
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}
