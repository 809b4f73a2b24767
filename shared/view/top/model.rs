//! The state a frame shows: pure, fed with telemetry samples and a clock, no IPC.

use std::collections::VecDeque;

use hdrhistogram::Histogram;

use finstack_data::attribution::{attribute, ByCause, CoreStalls};
use finstack_rt::latency::{LatencyFigures, LatencyHistogram, Outlier, HIGHEST_NS, LOWEST_NS, SIGNIFICANT_DIGITS};
use finstack_wire::samples::{command_flags, ParamSample, StallSample, TelemetrySample};

use super::TopError;

/// Length of the sliding window behind the rate and the "last 1 s" latencies: 1 s in ns.
pub const WINDOW_NS: u64 = 1_000_000_000;
/// Release time covered by one sparkline point: 50 ms in ns (5 cycles at 100 Hz). A point
/// holds the value of largest magnitude among its cycles, so a one-cycle spike stays visible.
pub const HISTORY_STEP_NS: u64 = 50_000_000;
/// Sparkline points kept per fin: 512 × 50 ms = 25.6 s.
pub const HISTORY_POINTS: usize = 512;
/// Sentinel stalls kept to attribute the misses `top` sees (the newest).
pub const STALLS_KEPT: usize = 4096;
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
    /// The measured position y (z) of each sparkline point: its newest cycle's, mm.
    z_mm: VecDeque<f64>,
    /// `release_ns / HISTORY_STEP_NS` of each sparkline point (the time axis of the heat map).
    steps: VecDeque<u64>,
    /// The response misses `top` received, by cause.
    seen_misses: ByCause,
    /// Live-parameter changes seen (`finstack set`, `[[schedule]]`), and the newest.
    live_changes: u64,
    last_change: Option<ParamSample>,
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
            z_mm: VecDeque::with_capacity(HISTORY_POINTS),
            steps: VecDeque::with_capacity(HISTORY_POINTS),
            seen_misses: ByCause::default(),
            live_changes: 0,
            last_change: None,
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
            if let Some(z) = self.z_mm.back_mut() {
                *z = s.y_mm;
            }
        } else {
            self.history_step = Some(step);
            push_bounded(&mut self.r_mm, s.r_mm);
            push_bounded(&mut self.u_v, s.u_v);
            push_bounded(&mut self.z_mm, s.y_mm);
            if self.steps.len() == HISTORY_POINTS {
                self.steps.pop_front();
            }
            self.steps.push_back(step);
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

    /// Live-parameter changes seen, and the newest.
    pub fn live_changes(&self) -> (u64, Option<&ParamSample>) {
        (self.live_changes, self.last_change.as_ref())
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

    /// The measured position z (y) per sparkline point (the newest cycle's of each
    /// [`HISTORY_STEP_NS`]), aligned with [`FinView::history_steps`], mm.
    pub fn z_history_mm(&self) -> &VecDeque<f64> {
        &self.z_mm
    }

    /// The time of each sparkline point, as `release_ns / HISTORY_STEP_NS`: the same step
    /// is the same time for every fin, which lines up the fins' rows in the heat map.
    pub fn history_steps(&self) -> &VecDeque<u64> {
        &self.steps
    }

    /// The mean z of the points in the steps `from..to` ([`FinView::history_steps`]); `None`
    /// when there is none (no telemetry then).
    pub fn mean_z_mm(&self, from: u64, to: u64) -> Option<f64> {
        let (mut sum, mut n) = (0.0, 0u32);
        for (step, z) in self.steps.iter().zip(&self.z_mm).rev() {
            if *step < from {
                break;
            }
            if *step < to && z.is_finite() {
                sum += z;
                n += 1;
            }
        }
        (n > 0).then(|| sum / f64::from(n))
    }

    /// The response misses received since `top` started, by cause, from each cycle's own
    /// evidence and the sentinel's stalls ([`finstack_data::attribution`]).
    pub fn seen_misses(&self) -> ByCause {
        self.seen_misses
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
    /// The controllers' core, whose sentinel's stalls attribute the misses.
    controller_core: u32,
    /// The response deadline, ns.
    deadline_ns: u64,
    /// The newest stalls of that core, oldest first.
    stalls: VecDeque<StallSample>,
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
        Ok(Self {
            title: "finstack top".into(),
            fins: fins.iter().map(|&id| FinView::new(id)).collect(),
            controller_core: finstack_config::RtConfig::default().controller_core as u32,
            deadline_ns: finstack_config::LoopConfig::default().deadline_ns(),
            stalls: VecDeque::new(),
        })
    }

    /// Sets the core the fins' controllers run on (`[rt] controller_core`) and their
    /// response deadline: what attributing a miss needs.
    pub fn with_timing(mut self, controller_core: usize, deadline_ns: u64) -> Self {
        self.controller_core = controller_core as u32;
        self.deadline_ns = deadline_ns;
        self
    }

    /// The core whose sentinel attributes the misses.
    pub fn controller_core(&self) -> u32 {
        self.controller_core
    }

    /// Feeds one stall of a sentinel; feed the stalls before the telemetry of the same frame
    /// (a sentinel publishes a stall before the late cycle it delayed can finish).
    pub fn observe_stall(&mut self, stall: &StallSample) {
        if stall.core != self.controller_core {
            return;
        }
        if self.stalls.len() == STALLS_KEPT {
            self.stalls.pop_front();
        }
        self.stalls.push_back(*stall);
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
        let cause = (sample.flags & command_flags::DEADLINE_MISS != 0).then(|| {
            let stalls = CoreStalls::from_samples(self.stalls.iter().copied());
            let response = sample.publish_ns.saturating_sub(sample.release_ns);
            let miss = Outlier::new(sample.k, sample.release_ns, response).with_evidence(sample.evidence());
            attribute(&miss, self.deadline_ns, &[self.controller_core], &stalls).cause
        });
        let Some(fin) = self.fins.iter_mut().find(|f| f.fin_id == fin_id) else { return false };
        if let Some(c) = cause {
            fin.seen_misses.add(c, 1);
        }
        fin.observe(sample);
        true
    }

    /// Feeds one live-parameter change of fin `fin_id` (`fin/<id>/params`); false when that
    /// fin is not shown.
    pub fn observe_params(&mut self, fin_id: u32, change: &ParamSample) -> bool {
        let Some(fin) = self.fins.iter_mut().find(|f| f.fin_id == fin_id) else { return false };
        fin.live_changes += 1;
        fin.last_change = Some(*change);
        true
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

    /// The clock of the last [`TopState::advance`], CLOCK_MONOTONIC ns.
    pub fn now_ns(&self) -> u64 {
        self.fins.first().map_or(0, |f| f.now_ns)
    }

    /// One fin, by id.
    pub fn fin(&self, fin_id: u32) -> Option<&FinView> {
        self.fins.iter().find(|f| f.fin_id == fin_id)
    }
}
