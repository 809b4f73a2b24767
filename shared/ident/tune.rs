//! The controller's gains searched on the fitted plant and a set of plants around it.
//!
//! [`tune`] searches the six gains of [`AdrcGains`] (ξ1, ξ2, k, α, δ, b0; `u_max_v` and the
//! discretisation stay as configured) with the in-process closed loop
//! ([`finstack_model::sim::simulate`]): the config's reference, period, saturation, schedule
//! and the plant's own noise and seed; no processes, no files.
//!
//! - **Objective.** Per plant, the tracking error r = z_d − y over the rows with
//!   `t_s ≥ skip_s` (1 s): its rms ([`Objective::Rms`]) or max |r| ([`Objective::Max`]). A run
//!   whose command or estimates turn non-finite scores +∞. The search adds the observer's
//!   excess over [`TuneOptions::observer_limit_mm`] (5 mm) mm for mm
//!   ([`Objective::penalised`]). Without it the search walks off along b0 → ∞ with k/b0
//!   fixed, where u → (k/b0)·fal(r) and ẑ1 is no estimate at all — on the lab fin below
//!   (20 s runs) max |ẑ1 − y| reached 402 mm with b0 = 8.2·10⁴ (robust) and 2·10⁷ mm with
//!   b0 = 1.2·10¹⁰ (nominal only): gains that a reseed of ẑ1 to y (after a hold or a switch)
//!   would wreck. With the guard the tuned b0 stays near the paper's (3 800–7 400), at a cost
//!   of 0.496 against 0.477 mm worst rms.
//! - **Robust.** The score is the worst over [`robust_set`]: the fitted plant, each of its
//!   five constants ±2σ, the lag ×0.5 and ×2, the delay + one period (14 plants).
//!   `robust: false` searches on the nominal alone and still reports every plant.
//! - **Coordinates** ([`TuneReport::parameterisation`]): x = [ln ω_o, ln ζ, ln(k/b0), ln b0,
//!   logit α, ln δ] with ξ1 = 2ζω_o, ξ2 = ω_o² — Gao's observer bandwidth with a free damping ζ
//!   (the bandwidth form is ζ = 1; the paper's gains are ζ = 0.11, so it could not start
//!   there), the loop gain k/b0, b0, and fal's shape. A bijection of the positive gains, so the
//!   start is exactly the config's gains. Logs because the gains span decades; Nelder–Mead is
//!   affine-invariant, so against plain (ln ξ1, ln ξ2, ln k, ln b0) the basis only sets the
//!   first simplex's directions — one step in ω_o moves ξ1 and ξ2 together as a bandwidth, one
//!   in b0 keeps the loop gain — and that measured better: worst rms over 12 lab fins (lag
//!   0.02–0.3 s × delay 0–0.03 s, 20 s runs, 300 evaluations, before the observer guard) was
//!   0.48 mm on average and 0.84 at worst in these 6 coordinates, against 0.52/0.98 in
//!   (ln ξ1, ln ξ2, ln k, ln b0), 0.53/1.14 bandwidth with α, δ fixed and 0.61/1.47 for plain
//!   logs with α, δ. Letting α and δ move is worth it (α ends near 0.5).
//! - **Optimizer.** argmin's Nelder–Mead (its particle swarm needs argmin's `rand` feature,
//!   off here), restarted from the best point: the first simplex steps ×8 in each gain (±3 in
//!   logit α; ×2 steps got stuck at 1.8–2.5 mm on a 0.3 s lag), each restart halves them, and
//!   when they are down to 1/128 a new cycle starts at full size if the last one improved.
//!   Each run stops at argmin's `sd_tolerance` = 10⁻³ × the best score.
//! - **Budget** N ([`TuneOptions::budget`], default [`DEFAULT_BUDGET`] = 1000) counts
//!   closed-loop evaluations: one evaluation simulates the run once on every searched plant.
//!   Scoring the start and the result is not counted, and neither is a restart's first vertex
//!   (the best point, already known). A budget below [`search_dims`] (the first simplex)
//!   searches nothing and returns the start.
//! - **Threads.** The plants of one evaluation are simulated in parallel on
//!   [`TuneOptions::threads`] scoped threads (default: all cores); a nominal-only search has
//!   one plant and so one thread. The search runs on its own thread; `progress` is called on
//!   the caller's, after every Nelder–Mead iteration.
//! - **Never worse.** `after` replaces `before` only when it scores strictly better on the
//!   searched score; otherwise `after` = `before` and [`TuneReport::note`] says so.
//!
//! Measured on the lab fin of the tests (the paper's fin with an 80 ms lag, a one-period
//! 10 ms delay, 0.1 mm noise; the 0.2 Hz 70 mm sine at 100 Hz for 40 s; standard errors 0.5 mm,
//! 1°/V, 1°/V, 0.2 mm/V, 0.2 mm/V; 2 threads on a machine shared with other builds):
//!
//! | gains | nominal rms | worst rms (its plant) | max \|ẑ1 − y\|, worst plant | search time |
//! |---|---|---|---|---|
//! | paper (Table 1) | 16.64 mm | 36.12 mm | 45 mm | — |
//! | robust rms tune, 1000 evaluations | 0.44 mm | 0.50 mm (lag ×0.5) | 5.0 mm | 15 s |
//! | nominal-only rms tune, 1000 evaluations | 0.32 mm | 8.22 mm (delay + 1 period) | 37 mm | 0.8 s |
//! | robust max tune (worst max \|r\| 1.19 mm) | 0.53 mm | 0.57 mm | 5.0 mm | 15 s |
//!
//! So robustness costs 0.12 mm rms on the nominal plant and buys 8.2 → 0.5 mm on the worst:
//! gains tuned on the nominal alone lose the loop when the delay is one period longer.

mod plants;
mod search;
#[cfg(test)]
mod tests;

use std::fmt;
use std::str::FromStr;
use std::sync::{mpsc, Arc};
use std::thread;
use std::time::Instant;

use finstack_model::params::{AdrcGains, FinParams};
use finstack_model::sim::SimSetup;
use serde::{Deserialize, Serialize};

pub use plants::{robust_set, NOMINAL};
use search::{Space, Tracker, WorstCase};

/// The default [`TuneOptions::budget`]: closed-loop evaluations of the search.
pub const DEFAULT_BUDGET: usize = 1000;

/// The default [`TuneOptions::observer_limit_mm`]: the paper's error bound (|r| < 5 mm after
/// the first second), applied to the observer's error ẑ1 − y.
pub const DEFAULT_OBSERVER_LIMIT_MM: f64 = 5.0;

/// What one plant's tracking error is scored by, over the rows with `t_s ≥ skip_s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// The rms of r = z_d − y, mm.
    #[default]
    Rms,
    /// The max of |r|, mm.
    Max,
}

impl Objective {
    /// This objective's figure of `s`, mm.
    pub fn of(self, s: &PlantScore) -> f64 {
        match self {
            Objective::Rms => s.rms_mm,
            Objective::Max => s.max_mm,
        }
    }

    /// What the search scores `s` by: [`Objective::of`] plus the observer's excess over
    /// `observer_limit_mm`, `max(0, observer_max_mm − limit)` (mm for mm), so that gains
    /// whose ẑ1 leaves y are pushed back continuously. NaN is scored +∞.
    pub fn penalised(self, s: &PlantScore, observer_limit_mm: f64) -> f64 {
        let v = self.of(s) + (s.observer_max_mm - observer_limit_mm).max(0.0);
        if v.is_nan() {
            f64::INFINITY
        } else {
            v
        }
    }
}

impl fmt::Display for Objective {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Objective::Rms => "rms",
            Objective::Max => "max",
        })
    }
}

/// An objective's name that is neither `rms` nor `max`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown objective {0:?} (expected rms or max)")]
pub struct ParseObjectiveError(pub String);

impl FromStr for Objective {
    type Err = ParseObjectiveError;

    /// `rms` or `max` (any case): usable as a clap `value_parser`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "rms" => Ok(Objective::Rms),
            "max" => Ok(Objective::Max),
            _ => Err(ParseObjectiveError(s.to_string())),
        }
    }
}

/// The fit's standard errors of the five model constants (and, when known, their
/// correlations), and how many of them the robust set moves the plant by ([`robust_set`]). A
/// standard error of 0 leaves that constant alone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PlantSpread {
    /// Standard error of f, mm.
    pub f_mm: f64,
    /// Standard error of f_θ, degrees per volt.
    pub f_theta_deg: f64,
    /// Standard error of f_ψ, degrees per volt.
    pub f_psi_deg: f64,
    /// Standard error of f_s1, mm per volt.
    pub f_s1_mm: f64,
    /// Standard error of f_s2, mm per volt.
    pub f_s2_mm: f64,
    /// The five constants' correlations, in the order f, f_θ, f_ψ, f_s1, f_s2 (the fit's
    /// `correlations`). With them the robust set moves the plant along the covariance's
    /// principal directions instead of one constant at a time.
    pub correlations: Option<[[f64; 5]; 5]>,
    /// The static map's 1σ band over the applied range, mm, and that range (signed u, V):
    /// with both, a move along a principal direction stops where the map has changed by
    /// `sigmas` bands anywhere over the range (the linear covariance overstates how far a
    /// poorly determined direction may go on this nonlinear map).
    pub map_band: Option<(f64, (f64, f64))>,
    /// How many standard errors each constant is moved by, both ways (default 2).
    pub sigmas: f64,
}

impl PlantSpread {
    /// The spread a fit reports: its five constants' standard errors (0 where one is not
    /// determined), their correlations, and the static map's band over the applied range.
    pub fn from_fit(fit: &crate::fit::FitReport) -> Self {
        let se = fit.std_errors;
        const MAP: [&str; 5] = ["f_mm", "f_theta_deg", "f_psi_deg", "f_s1_mm", "f_s2_mm"];
        let c = &fit.correlations;
        let index = MAP.map(|k| c.names.iter().position(|n| n == k));
        let correlations = (|| {
            let mut out = [[0.0; 5]; 5];
            for (i, a) in index.iter().enumerate() {
                for (j, b) in index.iter().enumerate() {
                    out[i][j] = *c.rows.get((*a)?)?.get((*b)?).filter(|x| x.is_finite())?;
                }
            }
            Some(out)
        })();
        Self {
            f_mm: se.f_mm.unwrap_or(0.0),
            f_theta_deg: se.f_theta_deg.unwrap_or(0.0),
            f_psi_deg: se.f_psi_deg.unwrap_or(0.0),
            f_s1_mm: se.f_s1_mm.unwrap_or(0.0),
            f_s2_mm: se.f_s2_mm.unwrap_or(0.0),
            correlations,
            map_band: fit.map_std_mm.map(|band| (band, fit.applied_u_signed_range_v)),
            ..Self::default()
        }
    }
}

impl Default for PlantSpread {
    fn default() -> Self {
        Self {
            f_mm: 0.0,
            f_theta_deg: 0.0,
            f_psi_deg: 0.0,
            f_s1_mm: 0.0,
            f_s2_mm: 0.0,
            correlations: None,
            map_band: None,
            sigmas: 2.0,
        }
    }
}

/// How [`tune`] searches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TuneOptions {
    /// What a plant's error is scored by.
    pub objective: Objective,
    /// The most closed-loop evaluations the search may spend; one evaluation simulates the
    /// whole run once on every searched plant. Below [`search_dims`] (what the first simplex
    /// needs) there is no search and the start is returned.
    pub budget: usize,
    /// Threads the plants of one evaluation are simulated on (0: all cores).
    pub threads: usize,
    /// The scoring window starts at `t_s ≥ skip_s`, s (default 1, the paper's "after the
    /// first second").
    pub skip_s: f64,
    /// The fit's uncertainty, which spans the robust set.
    pub spread: PlantSpread,
    /// Search on the whole robust set (true, the default: minimise the worst plant's score)
    /// or on the nominal plant alone (false). Both report every plant of the set.
    pub robust: bool,
    /// How far ẑ1 may leave y (max |ẑ1 − y| over the window, on every searched plant) before
    /// the score is penalised ([`Objective::penalised`]); default [`DEFAULT_OBSERVER_LIMIT_MM`],
    /// `f64::INFINITY` lets the observer go.
    pub observer_limit_mm: f64,
}

impl Default for TuneOptions {
    fn default() -> Self {
        Self {
            objective: Objective::Rms,
            budget: DEFAULT_BUDGET,
            threads: thread::available_parallelism().map_or(1, |n| n.get()),
            skip_s: 1.0,
            spread: PlantSpread::default(),
            robust: true,
            observer_limit_mm: DEFAULT_OBSERVER_LIMIT_MM,
        }
    }
}

/// The number of coordinates the gains are searched in (and so the evaluations the first
/// simplex needs besides the start).
pub const fn search_dims() -> usize {
    Space::DIMS
}

/// Where the search stands, after every Nelder–Mead iteration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TuneProgress {
    /// Nelder–Mead iterations so far, over all restarts.
    pub iteration: u64,
    /// Closed-loop evaluations so far.
    pub evaluations: usize,
    /// The best score so far, mm: the objective plus the observer's penalty
    /// ([`Objective::penalised`]), worst over the searched plants.
    pub best: f64,
    /// Time since the search started, s.
    pub elapsed_s: f64,
    /// Which restart of Nelder–Mead this is, from 0.
    pub restart: usize,
}

/// One plant's tracking error under one set of gains, over the scoring window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlantScore {
    /// The plant's label ([`robust_set`]).
    pub label: String,
    /// rms of r, mm (+∞, written `null`, when diverged).
    pub rms_mm: f64,
    /// max |r|, mm (+∞ when diverged).
    pub max_mm: f64,
    /// max |ẑ1 − y|, mm: how far the observer's estimate left the measurement (+∞ when
    /// diverged).
    pub observer_max_mm: f64,
    /// A command, estimate or error turned non-finite, or the window was empty.
    pub diverged: bool,
}

/// The six gains the search moves (a serialisable mirror of [`AdrcGains`], whose `u_max_v`
/// and discretisation stay as configured).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TunedGains {
    /// ξ1, 1/s.
    pub xi1: f64,
    /// ξ2, 1/s².
    pub xi2: f64,
    /// k.
    pub k: f64,
    /// α.
    pub alpha: f64,
    /// δ, mm.
    pub delta: f64,
    /// b0, mm/(V·s).
    pub b0: f64,
}

impl From<&AdrcGains> for TunedGains {
    fn from(g: &AdrcGains) -> Self {
        Self { xi1: g.xi1, xi2: g.xi2, k: g.k, alpha: g.alpha, delta: g.delta, b0: g.b0 }
    }
}

impl TunedGains {
    /// `base` with these six gains.
    pub fn to_gains(self, base: &AdrcGains) -> AdrcGains {
        AdrcGains {
            xi1: self.xi1,
            xi2: self.xi2,
            k: self.k,
            alpha: self.alpha,
            delta: self.delta,
            b0: self.b0,
            ..*base
        }
    }
}

/// A set of gains and how it tracks on every plant of the robust set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GainSet {
    /// The gains.
    pub gains: TunedGains,
    /// Each plant's score, in the order of [`TuneReport::plants`].
    pub per_plant: Vec<PlantScore>,
    /// The objective's worst over all the plants, mm.
    pub worst: f64,
    /// The objective on the nominal plant, mm.
    pub nominal: f64,
    /// What the search minimised, mm: the objective plus the observer's penalty
    /// ([`Objective::penalised`]), worst over the searched plants (all of them for a robust
    /// tune, the nominal alone otherwise).
    pub score: f64,
}

/// What [`tune`] found (the caller writes it as tune.json).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TuneReport {
    /// What a plant's error was scored by.
    pub objective: Objective,
    /// Searched on the whole robust set (true) or the nominal alone.
    pub robust: bool,
    /// The evaluation budget.
    pub budget: usize,
    /// Threads used.
    pub threads: usize,
    /// The search's coordinates.
    pub parameterisation: String,
    /// The observer's penalty threshold ([`TuneOptions::observer_limit_mm`]), mm.
    pub observer_limit_mm: f64,
    /// The labels of the robust set, the nominal first.
    pub plants: Vec<String>,
    /// The labels of the plants the search scored.
    pub searched: Vec<String>,
    /// The config's gains.
    pub before: GainSet,
    /// The tuned gains (`before` again when the search found nothing better).
    pub after: GainSet,
    /// Whether `after` beats `before` on the searched score.
    pub improved: bool,
    /// One sentence on the outcome.
    pub note: String,
    /// Nelder–Mead iterations, over all restarts.
    pub iterations: u64,
    /// Closed-loop evaluations spent (each: every searched plant simulated once).
    pub evaluations: usize,
    /// Nelder–Mead runs (the first and its restarts).
    pub restarts: usize,
    /// Wall time of the search, s.
    pub elapsed_s: f64,
    /// rms error on the nominal plant with the config's gains, mm.
    pub nominal_before_rms_mm: f64,
    /// rms error on the nominal plant with the tuned gains, mm.
    pub nominal_after_rms_mm: f64,
    /// The worst plant's rms error with the config's gains, mm.
    pub worst_before_rms_mm: f64,
    /// The worst plant's rms error with the tuned gains, mm.
    pub worst_after_rms_mm: f64,
}

impl TuneReport {
    /// The tuned gains as the controller takes them: `base` (the config's) with the six
    /// searched gains of `after`.
    pub fn tuned(&self, base: &AdrcGains) -> AdrcGains {
        self.after.gains.to_gains(base)
    }
}

/// Why [`tune`] could not search.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TuneError {
    /// The config's gains are not a valid start: ξ1, ξ2, k, δ, b0 must be finite and > 0 and
    /// 0 < α < 1.
    #[error("the start gains are not valid: {0}")]
    InvalidStart(String),
    /// The run has no row in the scoring window.
    #[error("the run ends at {end_s} s, before the scoring window starts at {skip_s} s")]
    NoWindow {
        /// The last row's time, s.
        end_s: f64,
        /// The window's start, s.
        skip_s: f64,
    },
    /// argmin refused the search (a bug, or an invalid solver setting).
    #[error("the optimizer failed: {0}")]
    Optimizer(String),
}

/// Each plant's score with `gains` on `setup`'s loop (its reference, period, saturation and
/// schedule; the plant replaced by each of `plants`), over `t_s ≥ opts.skip_s`, the plants
/// simulated on `opts.threads` threads.
pub fn score(
    setup: &SimSetup,
    gains: &AdrcGains,
    plants: &[(String, FinParams)],
    opts: &TuneOptions,
) -> Vec<PlantScore> {
    plants::score_all(setup, gains, plants, opts.skip_s, threads(opts))
}

fn threads(opts: &TuneOptions) -> usize {
    if opts.threads == 0 {
        thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        opts.threads
    }
}

fn check_start(base: &SimSetup, opts: &TuneOptions) -> Result<(), TuneError> {
    let g = &base.gains;
    let positive = [("xi1", g.xi1), ("xi2", g.xi2), ("k", g.k), ("delta", g.delta), ("b0", g.b0)];
    if let Some((name, v)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        return Err(TuneError::InvalidStart(format!("{name} = {v} (must be > 0)")));
    }
    if !(g.alpha > 0.0 && g.alpha < 1.0) {
        return Err(TuneError::InvalidStart(format!("alpha = {} (must be in (0, 1))", g.alpha)));
    }
    let end_s = base.last_k as f64 * base.period_s;
    if end_s < opts.skip_s - 1e-9 {
        return Err(TuneError::NoWindow { end_s, skip_s: opts.skip_s });
    }
    Ok(())
}

fn gain_set(base: &SimSetup, gains: &AdrcGains, plants: &[(String, FinParams)], opts: &TuneOptions) -> GainSet {
    let per_plant = score(base, gains, plants, opts);
    let worst = per_plant.iter().map(|s| opts.objective.of(s)).fold(0.0, f64::max);
    let nominal = opts.objective.of(&per_plant[0]);
    let searched = if opts.robust { &per_plant[..] } else { &per_plant[..1] };
    let score = searched.iter().map(|s| opts.objective.penalised(s, opts.observer_limit_mm)).fold(0.0, f64::max);
    GainSet { gains: gains.into(), per_plant, worst, nominal, score }
}

/// The search's own outcome: the best gains (`None`: nothing beat the start), and what
/// finding them took.
struct Searched {
    gains: Option<AdrcGains>,
    iterations: u64,
    evaluations: usize,
    restarts: usize,
    elapsed_s: f64,
}

/// Restarted Nelder–Mead from `base.gains` on `searched`, reporting to `progress` on this
/// thread while the search runs on another.
fn search(
    base: &SimSetup,
    searched: &[(String, FinParams)],
    start_score: f64,
    opts: &TuneOptions,
    mut progress: impl FnMut(&TuneProgress),
) -> Result<Searched, TuneError> {
    let space = Space { base: base.gains };
    let tracker = Arc::new(Tracker::new(space.coords(&base.gains), start_score));
    let cost = WorstCase {
        setup: base,
        plants: searched,
        space,
        objective: opts.objective,
        observer_limit_mm: opts.observer_limit_mm,
        skip_s: opts.skip_s,
        threads: threads(opts),
        budget: opts.budget,
        tracker: Arc::clone(&tracker),
    };
    let started = Instant::now();
    let (tx, rx) = mpsc::channel();
    let restarts = thread::scope(|s| {
        let runner = s.spawn(move || search::run(&cost, &tx));
        for p in rx {
            progress(&p);
        }
        runner.join().expect("the search thread panicked")
    })?;
    // Only a point that scored better than the start replaces it (the start's own x maps
    // back to the config's gains up to rounding, which must not count as a find).
    let (x, best) = tracker.best();
    let gains = if best < start_score { space.gains(&x) } else { None };
    let elapsed_s = started.elapsed().as_secs_f64();
    Ok(Searched { gains, iterations: tracker.iterations(), evaluations: tracker.evaluations(), restarts, elapsed_s })
}

/// Searches `base.gains`' six gains (ξ1, ξ2, k, α, δ, b0; `u_max_v` and the discretisation
/// stay) for the least worst-case tracking error over the robust set around `base.plant`
/// (or the nominal plant alone, `opts.robust = false`), with argmin's Nelder–Mead, restarted
/// from the best point, within `opts.budget` closed-loop evaluations. `progress` is called on
/// this thread after every iteration. The tuned gains are never worse than the start on the
/// searched score: when nothing better is found, `after` is `before`.
pub fn tune(base: &SimSetup, opts: &TuneOptions, progress: impl FnMut(&TuneProgress)) -> Result<TuneReport, TuneError> {
    check_start(base, opts)?;
    let plants = robust_set(&base.plant, &opts.spread, base.period_s);
    let searched = if opts.robust { &plants[..] } else { &plants[..1] };
    let before = gain_set(base, &base.gains, &plants, opts);
    let found =
        if opts.budget < search_dims() { None } else { Some(search(base, searched, before.score, opts, progress)?) };
    let candidate = found.as_ref().and_then(|f| f.gains).map(|g| gain_set(base, &g, &plants, opts));
    let improved = candidate.as_ref().is_some_and(|c| c.score < before.score);
    let after = if improved { candidate.expect("improved") } else { before.clone() };
    let note = match (&found, improved) {
        (None, _) => format!(
            "no search: a budget of {} is below the {} evaluations of the first simplex",
            opts.budget,
            search_dims()
        ),
        (Some(_), false) => "the search found nothing better than the config's gains; after = before".to_string(),
        (Some(_), true) => {
            format!("the searched {} score went from {:.3} mm to {:.3} mm", opts.objective, before.score, after.score)
        }
    };
    let rms_worst = |g: &GainSet| g.per_plant.iter().map(|s| s.rms_mm).fold(0.0, f64::max);
    Ok(TuneReport {
        objective: opts.objective,
        robust: opts.robust,
        budget: opts.budget,
        threads: threads(opts),
        parameterisation: search::PARAMETERISATION.to_string(),
        observer_limit_mm: opts.observer_limit_mm,
        plants: plants.iter().map(|(l, _)| l.clone()).collect(),
        searched: searched.iter().map(|(l, _)| l.clone()).collect(),
        nominal_before_rms_mm: before.per_plant[0].rms_mm,
        nominal_after_rms_mm: after.per_plant[0].rms_mm,
        worst_before_rms_mm: rms_worst(&before),
        worst_after_rms_mm: rms_worst(&after),
        before,
        after,
        improved,
        note,
        iterations: found.as_ref().map_or(0, |f| f.iterations),
        evaluations: found.as_ref().map_or(0, |f| f.evaluations),
        restarts: found.as_ref().map_or(0, |f| f.restarts),
        elapsed_s: found.as_ref().map_or(0.0, |f| f.elapsed_s),
    })
}
