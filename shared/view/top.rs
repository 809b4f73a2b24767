//! `finstack top`: a live terminal view of a running stack (DESIGN.md §2, §7).
//!
//! It reads `fin/<id>/telemetry` as an ordinary subscriber — one more reader of the samples the
//! controller already publishes — so it never slows down or disturbs the real-time loop. Three
//! layers, each usable on its own:
//!
//! - the model, [`TopState`]: pure, fed with [`TelemetrySample`]s and a clock, no IPC;
//! - the view, [`render`] (and [`render_to_string`] for headless use);
//! - the terminal loop, [`run_top`]: subscribes, drains, redraws every `refresh`, quits on
//!   q, Esc or Ctrl-C and restores the terminal on every way out.
//!
//! ```
//! use finstack::wire::samples::TelemetrySample;
//! use finstack::view::top::{render_to_string, TopState};
//! let mut top = TopState::new(&[3]).unwrap();
//! for k in 0..100u64 {
//!     let release_ns = k * 10_000_000; // a 10 ms period
//!     top.observe(3, &TelemetrySample { seq: k, k, release_ns, publish_ns: release_ns + 40_000, ..Default::default() });
//! }
//! top.advance(99 * 10_000_000);
//! assert_eq!(top.fin(3).unwrap().cycles(), 100);
//! assert!(render_to_string(&top, 100, 10).contains("cycles 100"));
//! ```

use std::collections::VecDeque;
use std::io::{IsTerminal, Stdout};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use crossterm::terminal::{disable_raw_mode, enable_raw_mode, EnterAlternateScreen, LeaveAlternateScreen};
use hdrhistogram::Histogram;
use ratatui::backend::{CrosstermBackend, TestBackend};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Paragraph, Sparkline};
use ratatui::{Frame, Terminal};

use crate::rt::latency::{LatencyFigures, LatencyHistogram, HIGHEST_NS, LOWEST_NS, SIGNIFICANT_DIGITS};
use crate::wire::ipc::{Ipc, IpcError, TopicSubscriber, MAX_SUBSCRIBER_BUFFER};
use crate::wire::samples::{command_flags, TelemetrySample};

/// Length of the sliding window behind the rate and the "last 1 s" latencies: 1 s in ns.
pub const WINDOW_NS: u64 = 1_000_000_000;
/// Release time covered by one sparkline point: 50 ms in ns (5 cycles at 100 Hz). A point
/// holds the value of largest magnitude among its cycles, so a one-cycle spike stays visible.
pub const HISTORY_STEP_NS: u64 = 50_000_000;
/// Sparkline points kept per fin: 512 × 50 ms = 25.6 s.
pub const HISTORY_POINTS: usize = 512;
/// Shortest accepted refresh interval.
pub const MIN_REFRESH: Duration = Duration::from_millis(10);
/// Longest accepted refresh interval: the subscriber buffer ([`MAX_SUBSCRIBER_BUFFER`]
/// samples) must not overflow between two drains at 100 Hz.
pub const MAX_REFRESH: Duration = Duration::from_secs(5);
/// iceoryx2 node name of `finstack top`.
pub const NODE_NAME: &str = "finstack-top";
/// Rows of one fin's panel: 2 border rows and 5 lines of figures.
const PANEL_HEIGHT: u16 = 7;
/// Width of the label in front of a sparkline, characters.
const SPARK_LABEL_WIDTH: u16 = 24;
/// Sparkline levels span 0..=SPARK_SCALE.
const SPARK_SCALE: u64 = 1000;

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

/// What the controller of a fin is doing, as far as its telemetry tells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// No telemetry received yet.
    Waiting,
    /// Closing the loop on fresh state.
    Run,
    /// Holding (u = 0, observer frozen): no fresh valid state ([`command_flags::HOLD`]).
    Hold,
    /// The last cycle of the run was received ([`command_flags::LAST`]).
    Ended,
    /// No telemetry within the last [`WINDOW_NS`]: the controller stopped or stalls.
    Stale,
}

impl Mode {
    /// The word shown in the view.
    pub fn label(self) -> &'static str {
        match self {
            Mode::Waiting => "waiting",
            Mode::Run => "run",
            Mode::Hold => "hold",
            Mode::Ended => "ended",
            Mode::Stale => "stale",
        }
    }

    fn color(self) -> Color {
        match self {
            Mode::Run => Color::Green,
            Mode::Hold => Color::Yellow,
            Mode::Stale => Color::Red,
            Mode::Waiting | Mode::Ended => Color::Gray,
        }
    }
}

/// Figures over the last [`WINDOW_NS`] of release times, as of the last [`TopState::advance`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WindowFigures {
    /// Cycles released in the window.
    pub count: u64,
    /// Cycle rate: (count − 1) / (last − first release in the window), Hz; 0 below 2 cycles.
    pub rate_hz: f64,
    /// Response (publish_ns − release_ns) over the window, ns.
    pub response: LatencyFigures,
}

/// One fin as `top` sees it.
#[derive(Debug, Clone)]
pub struct FinView {
    fin_id: u32,
    now_ns: u64,
    last: Option<TelemetrySample>,
    received: u64,
    lost: u64,
    state_source_switches: u64,
    since_start: LatencyHistogram,
    /// (release_ns, response_ns) of the cycles in the window, oldest first.
    window: VecDeque<(u64, u64)>,
    scratch: Histogram<u64>,
    window_figures: WindowFigures,
    /// `release_ns / HISTORY_STEP_NS` of the newest sparkline point.
    history_step: Option<u64>,
    r_mm: VecDeque<f64>,
    u_v: VecDeque<f64>,
}

impl FinView {
    fn new(fin_id: u32) -> Self {
        let scratch = Histogram::new_with_bounds(LOWEST_NS, HIGHEST_NS, SIGNIFICANT_DIGITS).expect("valid bounds");
        Self {
            fin_id,
            now_ns: 0,
            last: None,
            received: 0,
            lost: 0,
            state_source_switches: 0,
            since_start: LatencyHistogram::new(),
            window: VecDeque::new(),
            scratch,
            window_figures: WindowFigures::default(),
            history_step: None,
            r_mm: VecDeque::with_capacity(HISTORY_POINTS),
            u_v: VecDeque::with_capacity(HISTORY_POINTS),
        }
    }

    fn observe(&mut self, s: &TelemetrySample) {
        if let Some(prev) = &self.last {
            if prev.source_id == s.source_id && s.seq > prev.seq + 1 {
                self.lost += s.seq - prev.seq - 1;
            }
            if prev.state_source_id != s.state_source_id {
                self.state_source_switches += 1;
            }
        }
        let response_ns = s.publish_ns.saturating_sub(s.release_ns);
        self.since_start.record(response_ns);
        // Bounds the window even between two `advance` calls: nothing older than a second
        // before this release can be in the window of any later clock.
        evict_before(&mut self.window, s.release_ns);
        self.window.push_back((s.release_ns, response_ns));
        self.record_history(s);
        self.received += 1;
        self.last = Some(*s);
    }

    fn record_history(&mut self, s: &TelemetrySample) {
        let step = s.release_ns / HISTORY_STEP_NS;
        if self.history_step == Some(step) {
            keep_peak(self.r_mm.back_mut(), s.r_mm);
            keep_peak(self.u_v.back_mut(), s.u_v);
        } else {
            self.history_step = Some(step);
            push_bounded(&mut self.r_mm, s.r_mm);
            push_bounded(&mut self.u_v, s.u_v);
        }
    }

    fn advance(&mut self, now_ns: u64) {
        self.now_ns = now_ns;
        evict_before(&mut self.window, now_ns);
        self.scratch.reset();
        for &(_, response_ns) in &self.window {
            self.scratch.saturating_record(response_ns.max(LOWEST_NS));
        }
        let count = self.window.len() as u64;
        let span_ns = match (self.window.front(), self.window.back()) {
            (Some(first), Some(last)) => last.0.saturating_sub(first.0),
            _ => 0,
        };
        let rate_hz = if count >= 2 && span_ns > 0 { (count - 1) as f64 * 1e9 / span_ns as f64 } else { 0.0 };
        self.window_figures = WindowFigures { count, rate_hz, response: LatencyFigures::of(&self.scratch) };
    }

    /// The fin id.
    pub fn fin_id(&self) -> u32 {
        self.fin_id
    }

    /// The newest telemetry sample received.
    pub fn last(&self) -> Option<&TelemetrySample> {
        self.last.as_ref()
    }

    /// The controller's mode as of the last [`TopState::advance`].
    pub fn mode(&self) -> Mode {
        match &self.last {
            None => Mode::Waiting,
            Some(s) if s.flags & command_flags::LAST != 0 => Mode::Ended,
            Some(s) if self.now_ns.saturating_sub(s.release_ns) > WINDOW_NS => Mode::Stale,
            Some(s) if s.flags & command_flags::HOLD != 0 => Mode::Hold,
            Some(_) => Mode::Run,
        }
    }

    /// Cycles the controller has run (the newest `seq` + 1), including those before `top`
    /// started; 0 before the first sample.
    pub fn cycles(&self) -> u64 {
        self.last.map_or(0, |s| s.seq + 1)
    }

    /// Telemetry samples `top` received.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Samples `top` missed: gaps in `seq` from one controller (its buffer overflowed).
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// Times the state source the controller follows changed (hot swaps seen).
    pub fn state_source_switches(&self) -> u64 {
        self.state_source_switches
    }

    /// Rate and response over the last second, as of the last [`TopState::advance`].
    pub fn last_second(&self) -> &WindowFigures {
        &self.window_figures
    }

    /// Response (publish_ns − release_ns) of every cycle received, ns.
    pub fn since_start(&self) -> LatencyFigures {
        self.since_start.figures()
    }

    /// The error r for the sparkline: one point per [`HISTORY_STEP_NS`] (its largest |r|), the
    /// newest [`HISTORY_POINTS`], oldest first, mm.
    pub fn r_history_mm(&self) -> &VecDeque<f64> {
        &self.r_mm
    }

    /// The command u for the sparkline, like [`FinView::r_history_mm`], V.
    pub fn u_history_v(&self) -> &VecDeque<f64> {
        &self.u_v
    }
}

/// Drops the cycles released [`WINDOW_NS`] or more before `now_ns`: the window is
/// (now − 1 s, now].
fn evict_before(window: &mut VecDeque<(u64, u64)>, now_ns: u64) {
    while window.front().is_some_and(|&(release_ns, _)| release_ns.saturating_add(WINDOW_NS) <= now_ns) {
        window.pop_front();
    }
}

/// Replaces `point` by `v` when `v` is larger in magnitude (or the point is not finite).
fn keep_peak(point: Option<&mut f64>, v: f64) {
    if let Some(p) = point {
        if v.abs() > p.abs() || !p.is_finite() {
            *p = v;
        }
    }
}

fn push_bounded(history: &mut VecDeque<f64>, v: f64) {
    if history.len() == HISTORY_POINTS {
        history.pop_front();
    }
    history.push_back(v);
}

/// The model of `finstack top`: one [`FinView`] per fin, fed with telemetry; no IPC, no clock
/// of its own (the caller passes CLOCK_MONOTONIC ns to [`TopState::advance`]).
#[derive(Debug, Clone)]
pub struct TopState {
    title: String,
    fins: Vec<FinView>,
}

impl TopState {
    /// A state for `fins`, shown in this order. Rejects an empty list and duplicates.
    pub fn new(fins: &[u32]) -> Result<Self, TopError> {
        if fins.is_empty() {
            return Err(TopError::NoFins);
        }
        for (i, id) in fins.iter().enumerate() {
            if fins[..i].contains(id) {
                return Err(TopError::DuplicateFin(*id));
            }
        }
        Ok(Self { title: "finstack top".into(), fins: fins.iter().map(|&id| FinView::new(id)).collect() })
    }

    /// Sets the header line's title.
    pub fn with_title(mut self, title: impl Into<String>) -> Self {
        self.title = title.into();
        self
    }

    /// The header line's title.
    pub fn title(&self) -> &str {
        &self.title
    }

    /// Feeds one telemetry sample of fin `fin_id`; returns false (and ignores it) when that fin
    /// is not shown.
    pub fn observe(&mut self, fin_id: u32, sample: &TelemetrySample) -> bool {
        match self.fins.iter_mut().find(|f| f.fin_id == fin_id) {
            Some(fin) => {
                fin.observe(sample);
                true
            }
            None => false,
        }
    }

    /// Moves the clock to `now_ns` (CLOCK_MONOTONIC): drops cycles released more than
    /// [`WINDOW_NS`] ago from the windows and recomputes the window figures and modes. Call it
    /// once per frame, after feeding the new samples.
    pub fn advance(&mut self, now_ns: u64) {
        self.fins.iter_mut().for_each(|f| f.advance(now_ns));
    }

    /// The fins, in display order.
    pub fn fins(&self) -> &[FinView] {
        &self.fins
    }

    /// One fin, by id.
    pub fn fin(&self, fin_id: u32) -> Option<&FinView> {
        self.fins.iter().find(|f| f.fin_id == fin_id)
    }
}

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

/// Draws the whole view: a header line, then one panel per fin (in as many columns as the
/// height requires).
pub fn render(frame: &mut Frame, state: &TopState) {
    let [header, body] = Layout::vertical([Constraint::Length(1), Constraint::Min(0)]).areas(frame.area());
    let header_text = header_line(state, usize::from(header.width));
    frame.render_widget(Paragraph::new(header_text).style(Style::new().add_modifier(Modifier::BOLD)), header);
    for (fin, area) in state.fins.iter().zip(panel_areas(body, state.fins.len())) {
        render_fin(frame, area, fin);
    }
}

/// The quit hint, which the header always shows in full.
pub const QUIT_HINT: &str = "q or Ctrl-C quits";

/// The header for a terminal `width` columns wide: title, fin count, what "response" is and
/// the quit hint, dropping the least needed parts first (the response note, then the fin
/// count, then the end of the title) so that [`QUIT_HINT`] is never cut off.
pub fn header_line(state: &TopState, width: usize) -> String {
    let n = state.fins.len();
    let fins = format!("{n} fin{}", if n == 1 { "" } else { "s" });
    let sep = "  ·  ";
    let candidates = [
        [state.title.as_str(), &fins, "response = publish − release", QUIT_HINT].join(sep),
        [state.title.as_str(), &fins, QUIT_HINT].join(sep),
        [state.title.as_str(), QUIT_HINT].join(sep),
    ];
    if let Some(c) = candidates.iter().find(|c| c.chars().count() <= width) {
        return c.clone();
    }
    // a title too long for the line: cut it, keep the hint
    let room = width.saturating_sub(QUIT_HINT.chars().count() + 3);
    let title: String = state.title.chars().take(room.saturating_sub(1)).collect();
    if room == 0 {
        QUIT_HINT.to_string()
    } else {
        format!("{title}…  {QUIT_HINT}")
    }
}

/// Splits `area` into `n` panels of [`PANEL_HEIGHT`] rows, row-major, using as many columns
/// as needed for all of them to fit.
fn panel_areas(area: Rect, n: usize) -> Vec<Rect> {
    let per_column = usize::from((area.height / PANEL_HEIGHT).max(1));
    let columns = n.div_ceil(per_column).clamp(1, n.max(1));
    let rows = n.div_ceil(columns);
    let row_areas = Layout::vertical(vec![Constraint::Length(PANEL_HEIGHT); rows]).split(area);
    let column_constraints = vec![Constraint::Ratio(1, columns as u32); columns];
    row_areas.iter().flat_map(|&row| Layout::horizontal(column_constraints.clone()).split(row).to_vec()).collect()
}

fn render_fin(frame: &mut Frame, area: Rect, fin: &FinView) {
    let mode = fin.mode();
    let title = Line::from(vec![
        Span::raw(format!(" fin {} ", fin.fin_id)),
        Span::styled(format!("{} ", mode.label()), Style::new().fg(mode.color()).add_modifier(Modifier::BOLD)),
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
    format!(
        "cycles {}  recv {}  lost {}  {:.1} Hz  misses {misses}  skipped {skipped}  state src {state_src}{swaps}",
        fin.cycles(),
        fin.received(),
        fin.lost(),
        fin.last_second().rate_hz,
    )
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

/// Renders `state` into a `width` × `height` character grid (ratatui's `TestBackend`) and
/// returns it as text: one line per row, trailing spaces removed.
pub fn render_to_string(state: &TopState, width: u16, height: u16) -> String {
    let mut terminal = Terminal::new(TestBackend::new(width, height)).expect("the test backend never fails");
    terminal.draw(|frame| render(frame, state)).expect("the test backend never fails");
    let buffer = terminal.backend().buffer();
    let mut text = String::new();
    for y in 0..buffer.area.height {
        let row: String = (0..buffer.area.width).map(|x| buffer[(x, y)].symbol()).collect();
        text.push_str(row.trim_end());
        text.push('\n');
    }
    text
}

/// One fin's subscription. Declared before the node so that it is dropped first.
struct Feed {
    subscriber: TopicSubscriber<TelemetrySample>,
    ipc: Ipc,
}

fn open_feeds(prefix: &str, fins: &[u32]) -> Result<Vec<Feed>, TopError> {
    fins.iter()
        .map(|&fin| {
            let ipc = Ipc::open(prefix, NODE_NAME, fin)?;
            let subscriber = ipc.subscriber::<TelemetrySample>(MAX_SUBSCRIBER_BUFFER)?;
            Ok(Feed { subscriber, ipc })
        })
        .collect()
}

/// Drains every feed into `state`; returns the samples taken.
fn drain_feeds(feeds: &[Feed], state: &mut TopState) -> Result<usize, TopError> {
    let mut n = 0;
    for feed in feeds {
        let fin = feed.ipc.fin_id();
        n += feed.subscriber.drain(|s| {
            state.observe(fin, &s);
        })?;
    }
    Ok(n)
}

type PanicHook = Box<dyn Fn(&std::panic::PanicHookInfo<'_>) + Sync + Send + 'static>;

/// Raw mode plus the alternate screen; leaving them (and showing the cursor again) on drop,
/// and before a panic message is printed.
struct Screen {
    previous_hook: Arc<PanicHook>,
}

fn restore_terminal() {
    let _ = crossterm::execute!(std::io::stdout(), LeaveAlternateScreen, crossterm::cursor::Show);
    let _ = disable_raw_mode();
}

impl Screen {
    fn enter() -> Result<Self, TopError> {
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
fn wait_for_quit(timeout: Duration) -> Result<bool, TopError> {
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

fn event_loop(
    terminal: &mut Terminal<CrosstermBackend<Stdout>>,
    feeds: &[Feed],
    state: &mut TopState,
    refresh: Duration,
) -> Result<(), TopError> {
    loop {
        drain_feeds(feeds, state)?;
        state.advance(crate::rt::now_ns());
        terminal.draw(|frame| render(frame, state)).map_err(terminal_err("draw"))?;
        if wait_for_quit(refresh)? || crate::rt::termination_requested() {
            return Ok(());
        }
    }
}

/// Runs `finstack top`: subscribes to `fin/<id>/telemetry` of each of `fins` under the
/// iceoryx2 `prefix` (one node per fin, named [`NODE_NAME`], via [`Ipc::open`]) and redraws
/// every `refresh` (10 ms … 5 s; 250 ms suits a person) until q, Esc or Ctrl-C, or SIGINT /
/// SIGTERM (it installs [`crate::rt::install_termination_handler`]). Fins whose stack is not
/// running yet show "waiting" and appear when it starts. The terminal is restored on every
/// way out, errors and panics included. All iceoryx2 ports stay on the calling thread. On
/// the way out, when no other node uses `prefix` any more, its iceoryx2 management segment is
/// removed too ([`crate::wire::ipc::clean_up_domain`]), so that `top` leaves nothing behind.
pub fn run_top(prefix: &str, fins: &[u32], refresh: Duration) -> Result<(), TopError> {
    if !(MIN_REFRESH..=MAX_REFRESH).contains(&refresh) {
        return Err(TopError::InvalidRefresh(refresh));
    }
    let mut state = TopState::new(fins)?.with_title(format!("finstack top  ·  prefix {prefix}"));
    if !std::io::stdout().is_terminal() {
        return Err(TopError::NotATerminal);
    }
    let result = watch(prefix, fins, refresh, &mut state);
    // Best effort: a failed clean-up only leaves the segment for the next user of the prefix.
    let _ = crate::wire::ipc::clean_up_domain(prefix);
    result
}

/// Opens the feeds and runs the view until the user quits; the nodes are dropped on return.
fn watch(prefix: &str, fins: &[u32], refresh: Duration, state: &mut TopState) -> Result<(), TopError> {
    let feeds = open_feeds(prefix, fins)?;
    crate::rt::install_termination_handler();
    let _screen = Screen::enter()?;
    let mut terminal =
        Terminal::new(CrosstermBackend::new(std::io::stdout())).map_err(terminal_err("open the terminal"))?;
    terminal.clear().map_err(terminal_err("clear"))?;
    event_loop(&mut terminal, &feeds, state, refresh)
}
