//! One fin's panel: its mode, counters, response figures and the sparklines of r and u;
//! the one-fin view draws it alone, the several-fin view beside the rows.

use std::collections::VecDeque;

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Paragraph, Sparkline};
use ratatui::Frame;

use super::model::{FinView, Mode};
use finstack_rt::latency::LatencyFigures;

/// Rows of one fin's panel: 2 border rows and 5 lines of figures.
pub(super) const PANEL_HEIGHT: u16 = 7;

/// Width of the label in front of a sparkline, characters.
const SPARK_LABEL_WIDTH: u16 = 24;

/// Sparkline levels span 0..=SPARK_SCALE.
pub(super) const SPARK_SCALE: u64 = 1000;

/// The sparkline's bars: ratatui's nine levels, except that the lowest level (the most
/// negative value shown, e.g. u = −u_max) draws the lowest bar `▁` instead of a blank, so that
/// a value at the bottom of the scale is never mistaken for missing data. Columns without
/// data stay blank.
pub const SPARK_BARS: ratatui::symbols::bar::Set =
    ratatui::symbols::bar::Set { empty: ratatui::symbols::bar::ONE_EIGHTH, ..ratatui::symbols::bar::NINE_LEVELS };

/// Maps `values` onto sparkline levels 0..=1000 with 0 at mid-height (500): the scale is
/// symmetric, ±max|v|, so a bar above the middle is a positive value. Non-finite values map to
/// the middle; all-zero input gives all 500.
pub fn sparkline_levels(values: impl IntoIterator<Item = f64> + Clone) -> Vec<u64> {
    let bound = values.clone().into_iter().filter(|v| v.is_finite()).fold(0.0f64, |m, v| m.max(v.abs()));
    let half = SPARK_SCALE as f64 / 2.0;
    values
        .into_iter()
        .map(|v| if v.is_finite() && bound > 0.0 { (half + half * v / bound).round() as u64 } else { half as u64 })
        .collect()
}

/// Splits `area` into `n` panels of [`PANEL_HEIGHT`] rows, row-major, using as many columns
/// as needed for all of them to fit.
pub(super) fn panel_areas(area: Rect, n: usize) -> Vec<Rect> {
    let per_column = usize::from((area.height / PANEL_HEIGHT).max(1));
    let columns = n.div_ceil(per_column).clamp(1, n.max(1));
    let rows = n.div_ceil(columns);
    let row_areas = Layout::vertical(vec![Constraint::Length(PANEL_HEIGHT); rows]).split(area);
    let column_constraints = vec![Constraint::Ratio(1, columns as u32); columns];
    row_areas.iter().flat_map(|&row| Layout::horizontal(column_constraints.clone()).split(row).to_vec()).collect()
}

pub(super) fn render_fin(frame: &mut Frame, area: Rect, fin: &FinView) {
    let mode = fin.mode();
    let title = Line::from(vec![
        Span::raw(format!(" fin {} ", fin.fin_id())),
        Span::styled(format!("{} ", mode.label()), Style::new().fg(mode_color(mode)).add_modifier(Modifier::BOLD)),
    ]);
    let block = Block::bordered().title(title);
    let inner = block.inner(area);
    frame.render_widget(block, area);
    let lines: [Rect; 5] = Layout::vertical([Constraint::Length(1); 5]).areas(inner);
    frame.render_widget(Paragraph::new(counters_line(fin)), lines[0]);
    let window = fin.last_second();
    frame.render_widget(Paragraph::new(latency_line("last 1 s", &window.response)), lines[1]);
    frame.render_widget(Paragraph::new(latency_line("all     ", &fin.since_start())), lines[2]);
    let last = fin.last();
    let r_label = format!("r {:>9} mm", last.map_or("–".into(), |s| format!("{:.3}", s.r_mm)));
    render_history(frame, lines[3], r_label, fin.r_history_mm(), Color::Cyan);
    let u_label = format!("u {:>9} V ", last.map_or("–".into(), |s| format!("{:.3}", s.u_v)));
    render_history(frame, lines[4], u_label, fin.u_history_v(), Color::Magenta);
}

fn counters_line(fin: &FinView) -> String {
    let (misses, skipped, state_src) = fin.last().map_or(("–".into(), "–".into(), "–".into()), |s| {
        (s.misses.to_string(), s.skipped_periods.to_string(), s.state_source_id.to_string())
    });
    let swaps = match fin.state_source_switches() {
        0 => String::new(),
        1 => " (1 swap)".into(),
        n => format!(" ({n} swaps)"),
    };
    let seen = fin.seen_misses();
    let causes = if seen.total() == 0 {
        String::new()
    } else {
        format!(" (seen: {} platform, {} stack, {} unexplained)", seen.platform, seen.stack, seen.unexplained)
    };
    format!(
        "cycles {}  recv {}  lost {}  {:.1} Hz  misses {misses}{causes}  skipped {skipped}  state src {state_src}{swaps}{}",
        fin.cycles(),
        fin.received(),
        fin.lost(),
        fin.last_second().rate_hz,
        live_change_text(fin),
    )
}

/// `  set controller.k 50→60 @k 412 (+2)`: the newest live change, and how many others were
/// seen; empty before the first.
pub(super) fn live_change_text(fin: &FinView) -> String {
    let (n, Some(last)) = fin.live_changes() else { return String::new() };
    let name = finstack_model::live::LiveParam::from_code(last.param).map_or("?", |p| p.key());
    let more = if n > 1 { format!(" (+{})", n - 1) } else { String::new() };
    format!("  set {name} {}→{} @k {}{more}", last.from, last.to, last.k)
}

fn latency_line(label: &str, f: &LatencyFigures) -> String {
    let us = |ns: u64| if f.count == 0 { "–".to_string() } else { format!("{:.1} µs", ns as f64 / 1e3) };
    format!("response {label}  p50 {}  p99 {}  max {}", us(f.p50), us(f.p99), us(f.max))
}

fn render_history(frame: &mut Frame, area: Rect, label: String, history: &VecDeque<f64>, color: Color) {
    let [label_area, spark_area] =
        Layout::horizontal([Constraint::Length(SPARK_LABEL_WIDTH), Constraint::Min(0)]).areas(area);
    let bound = history.iter().filter(|v| v.is_finite()).fold(0.0f64, |m, v| m.max(v.abs()));
    frame.render_widget(Paragraph::new(format!("{label} ±{bound:<7.2}")), label_area);
    let shown = history.len().min(usize::from(spark_area.width));
    let levels = sparkline_levels(history.iter().skip(history.len() - shown).copied());
    let spark = Sparkline::default().data(&levels).max(SPARK_SCALE).bar_set(SPARK_BARS).style(Style::new().fg(color));
    frame.render_widget(spark, spark_area);
}

pub(super) fn mode_color(mode: Mode) -> Color {
    match mode {
        Mode::Run => Color::Green,
        Mode::Hold => Color::Yellow,
        Mode::Stale => Color::Red,
        Mode::Waiting | Mode::Ended => Color::Gray,
    }
}
