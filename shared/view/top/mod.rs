//! `finstack top`: a live terminal view of a running stack (DESIGN.md §2, §7).
//!
//! It reads `fin/<id>/telemetry` as an ordinary subscriber — one more reader of the samples the
//! controller already publishes — so it never slows down or disturbs the real-time loop. Three
//! layers, each usable on its own:
//!
//! - the model, [`TopState`] (`model`): pure, fed with
//!   [`TelemetrySample`](finstack_wire::samples::TelemetrySample)s and a clock, no IPC;
//! - the view, [`render`] (and [`render_to_string`] / [`render_to_buffer`] for headless use)
//!   (`view`): one fin's panel, or for several fins a row per fin beside a fin × time heat
//!   map of z (`rows`);
//! - the feeds, [`TopFeeds`]: the iceoryx2 subscriptions, drained into the model (`feed`);
//! - the terminal loop, [`run_top`]: subscribes, drains, redraws every `refresh`,
//!   quits on q, Esc or Ctrl-C and restores the terminal on every way out (`terminal`).
//!
//! ```
//! use finstack_wire::samples::TelemetrySample;
//! use finstack_view::top::{render_to_string, TopState};
//! let mut top = TopState::new(&[3]).unwrap();
//! for k in 0..100u64 {
//!     let release_ns = k * 10_000_000; // a 10 ms period
//!     top.observe(3, &TelemetrySample { seq: k, k, release_ns, publish_ns: release_ns + 40_000, ..Default::default() });
//! }
//! top.advance(99 * 10_000_000);
//! assert_eq!(top.fin(3).unwrap().cycles(), 100);
//! assert!(render_to_string(&top, 100, 10).contains("cycles 100"));
//! ```

use std::io::{IsTerminal, Stdout};
use std::time::Duration;

use ratatui::backend::CrosstermBackend;
use ratatui::Terminal;

use finstack_wire::ipc::IpcError;

mod feed;
mod model;
mod panel;
mod rows;
mod terminal;
mod view;

pub use feed::TopFeeds;
pub use model::{FinView, Mode, TopState, WindowFigures, HISTORY_POINTS, HISTORY_STEP_NS, WINDOW_NS};
pub use panel::{sparkline_levels, SPARK_BARS};
pub use rows::{focus_fin, heat_cells, HEAT_COLUMN_NS};
pub use view::{header_line, render, render_to_buffer, render_to_string, QUIT_HINT};

/// Shortest accepted refresh interval.
pub const MIN_REFRESH: Duration = Duration::from_millis(10);
/// Longest accepted refresh interval: the subscriber buffer ([`finstack_wire::ipc::MAX_SUBSCRIBER_BUFFER`]
/// samples) must not overflow between two drains at 100 Hz.
pub const MAX_REFRESH: Duration = Duration::from_secs(5);
/// iceoryx2 node name of `finstack top`.
pub const NODE_NAME: &str = "finstack-top";

/// Why `finstack top` could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TopError {
    /// The fin list is empty.
    #[error("no fins to show: give at least one fin id")]
    NoFins,
    /// The same fin id was given twice.
    #[error("fin {0} is listed twice")]
    DuplicateFin(u32),
    /// The refresh interval is outside [`MIN_REFRESH`]..=[`MAX_REFRESH`].
    #[error("refresh = {0:?}: must be between {MIN_REFRESH:?} and {MAX_REFRESH:?}")]
    InvalidRefresh(Duration),
    /// Standard output is not a terminal (use [`render_to_string`] for headless output).
    #[error("`finstack top` needs a terminal on standard output")]
    NotATerminal,
    /// The remote feed (`finstack top --connect`) failed.
    #[error("{0}")]
    Remote(String),
    /// Opening the node or a subscription, or receiving, failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// A terminal operation (raw mode, alternate screen, drawing, reading keys) failed.
    #[error("terminal: {op}: {source}")]
    Terminal {
        /// What was being done.
        op: &'static str,
        /// The I/O error.
        source: std::io::Error,
    },
}

fn terminal_err(op: &'static str) -> impl FnOnce(std::io::Error) -> TopError {
    move |source| TopError::Terminal { op, source }
}

fn event_loop(
    tui: &mut Terminal<CrosstermBackend<Stdout>>,
    drain: &mut dyn FnMut(&mut TopState) -> Result<usize, TopError>,
    state: &mut TopState,
    refresh: Duration,
) -> Result<(), TopError> {
    loop {
        drain(state)?;
        state.advance(finstack_rt::now_ns());
        tui.draw(|frame| render(frame, state)).map_err(terminal_err("draw"))?;
        if terminal::wait_for_quit(refresh)? || finstack_rt::termination_requested() {
            return Ok(());
        }
    }
}

/// Runs `finstack top`: subscribes to `fin/<id>/telemetry` of each of `fins` under the
/// iceoryx2 `prefix` (one node per fin, named [`NODE_NAME`], via [`finstack_wire::ipc::Ipc::open`]) and redraws
/// every `refresh` (10 ms … 5 s; 250 ms suits a person) until q, Esc or Ctrl-C, or SIGINT /
/// SIGTERM (it installs [`finstack_rt::install_termination_handler`]). Fins whose stack is not
/// running yet show "waiting" and appear when it starts. The terminal is restored on every
/// way out, errors and panics included. All iceoryx2 ports stay on the calling thread. On
/// the way out, when no other node uses `prefix` any more, its iceoryx2 management segment is
/// removed too ([`finstack_wire::ipc::clean_up_domain`]), so that `top` leaves nothing behind.
///
/// Misses are attributed live against the sentinel of `controller_core` with the response
/// deadline `deadline_ns` (the config's `[rt] controller_core` and `[loop] deadline_s`).
pub fn run_top(
    prefix: &str,
    fins: &[u32],
    refresh: Duration,
    controller_core: usize,
    deadline_ns: u64,
) -> Result<(), TopError> {
    if !(MIN_REFRESH..=MAX_REFRESH).contains(&refresh) {
        return Err(TopError::InvalidRefresh(refresh));
    }
    let mut state = TopState::new(fins)?
        .with_title(format!("finstack top  ·  prefix {prefix}"))
        .with_timing(controller_core, deadline_ns);
    if !std::io::stdout().is_terminal() {
        return Err(TopError::NotATerminal);
    }
    let result = watch(prefix, fins, refresh, &mut state);
    // Best effort: a failed clean-up only leaves the segment for the next user of the prefix.
    let _ = finstack_wire::ipc::clean_up_domain(prefix);
    result
}

/// Opens the feeds and runs the view until the user quits; the nodes are dropped on return.
fn watch(prefix: &str, fins: &[u32], refresh: Duration, state: &mut TopState) -> Result<(), TopError> {
    let feeds = TopFeeds::open(prefix, fins, state.controller_core())?;
    show(&mut |state: &mut TopState| feeds.drain(state), state, refresh)
}

/// The terminal part of `finstack top` with any feed: `drain` moves what arrived into the
/// state each frame (the iceoryx2 feeds here; `finstack top --connect`'s Zenoh subscription in
/// [`finstack_ops::remote`]). Redraws every `refresh` until q, Esc, Ctrl-C or SIGINT/SIGTERM.
pub fn show(
    drain: &mut dyn FnMut(&mut TopState) -> Result<usize, TopError>,
    state: &mut TopState,
    refresh: Duration,
) -> Result<(), TopError> {
    if !(MIN_REFRESH..=MAX_REFRESH).contains(&refresh) {
        return Err(TopError::InvalidRefresh(refresh));
    }
    if !std::io::stdout().is_terminal() {
        return Err(TopError::NotATerminal);
    }
    finstack_rt::install_termination_handler();
    let _screen = terminal::Screen::enter()?;
    let mut tui = Terminal::new(CrosstermBackend::new(std::io::stdout())).map_err(terminal_err("open the terminal"))?;
    tui.clear().map_err(terminal_err("clear"))?;
    event_loop(&mut tui, drain, state, refresh)
}
