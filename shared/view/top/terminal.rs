//! The terminal: raw mode and the alternate screen for as long as `top` runs, and the keys
//! that end it.

use std::sync::Arc;
use std::time::{Duration, Instant};

use ratatui::crossterm;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use ratatui::crossterm::terminal::{disable_raw_mode, enable_raw_mode, EnterAlternateScreen, LeaveAlternateScreen};

use super::{terminal_err, TopError};

type PanicHook = Box<dyn Fn(&std::panic::PanicHookInfo<'_>) + Sync + Send + 'static>;

/// Raw mode plus the alternate screen; leaving them (and showing the cursor again) on drop,
/// and before a panic message is printed.
pub(super) struct Screen {
    previous_hook: Arc<PanicHook>,
}

fn restore_terminal() {
    let _ = crossterm::execute!(std::io::stdout(), LeaveAlternateScreen, crossterm::cursor::Show);
    let _ = disable_raw_mode();
}

impl Screen {
    pub(super) fn enter() -> Result<Self, TopError> {
        enable_raw_mode().map_err(terminal_err("enable raw mode"))?;
        let previous_hook = Arc::new(std::panic::take_hook());
        let previous = Arc::clone(&previous_hook);
        std::panic::set_hook(Box::new(move |info| {
            restore_terminal();
            previous(info);
        }));
        let screen = Screen { previous_hook };
        crossterm::execute!(std::io::stdout(), EnterAlternateScreen, crossterm::cursor::Hide)
            .map_err(terminal_err("enter the alternate screen"))?;
        Ok(screen)
    }
}

impl Drop for Screen {
    fn drop(&mut self) {
        restore_terminal();
        // Put the previous panic hook back (set_hook panics while panicking; then ours stays,
        // which only restores the terminal again and defers to the previous one).
        if !std::thread::panicking() {
            let previous = Arc::clone(&self.previous_hook);
            std::panic::set_hook(Box::new(move |info| previous(info)));
        }
    }
}

/// Whether a key asks to quit: q, Q, Esc or Ctrl-C.
fn is_quit(key: &KeyEvent) -> bool {
    key.kind == KeyEventKind::Press
        && (matches!(key.code, KeyCode::Char('q' | 'Q') | KeyCode::Esc)
            || (key.code == KeyCode::Char('c') && key.modifiers.contains(KeyModifiers::CONTROL)))
}

/// Waits up to `timeout` for input; returns whether the user asked to quit. Returns early
/// (false) on a resize so that the view is redrawn at once.
pub(super) fn wait_for_quit(timeout: Duration) -> Result<bool, TopError> {
    let end = Instant::now() + timeout;
    loop {
        let left = end.saturating_duration_since(Instant::now());
        let ready = match event::poll(left) {
            Ok(ready) => ready,
            // A signal: the caller looks at `termination_requested`.
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => return Ok(false),
            Err(e) => return Err(terminal_err("poll input")(e)),
        };
        if left.is_zero() || !ready {
            return Ok(false);
        }
        match event::read().map_err(terminal_err("read input"))? {
            Event::Key(key) if is_quit(&key) => return Ok(true),
            Event::Resize(..) => return Ok(false),
            _ => {}
        }
    }
}
