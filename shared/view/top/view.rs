//! Drawing a frame with ratatui: a header line, then the panel of the one fin (`panel`), or
//! for several fins a row each beside the heat map of z (`rows`).

use ratatui::backend::TestBackend;
use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Modifier, Style};
use ratatui::widgets::Paragraph;
use ratatui::{Frame, Terminal};

use super::model::TopState;
use super::panel::{panel_areas, render_fin};

/// Draws the whole view: a header line, then the fin's panel; for several fins, a row per fin
/// beside the fin × time heat map of z, the colour scale, and the panel of one fin when
/// there is room (see `rows`).
pub fn render(frame: &mut Frame, state: &TopState) {
    let [header, body] = Layout::vertical([Constraint::Length(1), Constraint::Min(0)]).areas(frame.area());
    let header_text = header_line(state, usize::from(header.width));
    frame.render_widget(Paragraph::new(header_text).style(Style::new().add_modifier(Modifier::BOLD)), header);
    if state.fins().len() > 1 {
        super::rows::render_rows(frame, body, state);
        return;
    }
    for (fin, area) in state.fins().iter().zip(panel_areas(body, state.fins().len())) {
        render_fin(frame, area, fin);
    }
}

/// The quit hint, which the header always shows in full.
pub const QUIT_HINT: &str = "q or Ctrl-C quits";

/// The header for a terminal `width` columns wide: title, fin count, what "response" is and
/// the quit hint, dropping the least needed parts first (the response note, then the fin
/// count, then the end of the title) so that [`QUIT_HINT`] is never cut off.
pub fn header_line(state: &TopState, width: usize) -> String {
    let n = state.fins().len();
    let fins = format!("{n} fin{}", if n == 1 { "" } else { "s" });
    let sep = "  ·  ";
    let candidates = [
        [state.title(), &fins, "response = publish − release", QUIT_HINT].join(sep),
        [state.title(), &fins, QUIT_HINT].join(sep),
        [state.title(), QUIT_HINT].join(sep),
    ];
    if let Some(c) = candidates.iter().find(|c| c.chars().count() <= width) {
        return c.clone();
    }
    // a title too long for the line: cut it, keep the hint
    let room = width.saturating_sub(QUIT_HINT.chars().count() + 3);
    let title: String = state.title().chars().take(room.saturating_sub(1)).collect();
    if room == 0 {
        QUIT_HINT.to_string()
    } else {
        format!("{title}…  {QUIT_HINT}")
    }
}

/// Renders `state` into a `width` × `height` cell buffer (ratatui's `TestBackend`): the
/// symbols and the colours, for headless checks of the heat map.
pub fn render_to_buffer(state: &TopState, width: u16, height: u16) -> Buffer {
    let mut terminal = Terminal::new(TestBackend::new(width, height)).expect("the test backend never fails");
    terminal.draw(|frame| render(frame, state)).expect("the test backend never fails");
    terminal.backend().buffer().clone()
}

/// Renders `state` into a `width` × `height` character grid (ratatui's `TestBackend`) and
/// returns it as text: one line per row, trailing spaces removed.
pub fn render_to_string(state: &TopState, width: u16, height: u16) -> String {
    let buffer = render_to_buffer(state, width, height);
    let mut text = String::new();
    for y in 0..buffer.area.height {
        let row: String = (0..buffer.area.width).map(|x| buffer[(x, y)].symbol()).collect();
        text.push_str(row.trim_end());
        text.push('\n');
    }
    text
}
