//! The search itself: the coordinates the gains are searched in ([`Space`]), the closed-loop
//! cost argmin minimises ([`WorstCase`]), and the restarted Nelder–Mead runs ([`run`]).

use std::f64::consts::LN_2;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use argmin::core::observers::{Observe, ObserverMode};
use argmin::core::{CostFunction, Error, Executor, IterState, KV};
use argmin::solver::neldermead::NelderMead;
use finstack_model::params::{AdrcGains, FinParams};
use finstack_model::sim::SimSetup;

use super::plants::score_all;
use super::{Objective, TuneError, TuneProgress};

/// α is kept inside [ALPHA_EDGE, 1 − ALPHA_EDGE] (the logistic of a large coordinate rounds
/// to exactly 0 or 1).
const ALPHA_EDGE: f64 = 1e-6;

/// The search's coordinates, in words (the report's `parameterisation`).
pub const PARAMETERISATION: &str = "x = [ln ω_o, ln ζ, ln(k/b0), ln b0, logit α, ln δ], ξ1 = 2ζω_o, ξ2 = ω_o²; \
     first simplex ×8 (logit ±3) along each, halved at every restart";

/// The coordinates of the search, `x = [ln ω_o, ln ζ, ln(k/b0), ln b0, logit α, ln δ]` with
/// ξ1 = 2ζω_o and ξ2 = ω_o²: Gao's observer bandwidth ω_o with a damping ζ that his
/// bandwidth form fixes at 1 (the paper's gains have ζ = 10/(2·√2000) = 0.11), the loop gain
/// k/b0 of u = (k·fal(r) − ẑ2)/b0, the model's input gain b0, and fal's shape. Every gain set
/// with ξ1, ξ2, k, b0, δ > 0 and 0 < α < 1 maps to exactly one x and back, so the search
/// starts exactly at the config's gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Space {
    /// The gains the coordinates leave alone (u_max_v, the discretisation).
    pub base: AdrcGains,
}

/// How far the first simplex reaches from the start along each coordinate of [`Space`]:
/// ×8 in ω_o, ζ, k/b0, b0 and δ, ±3 in logit α (α 0.75 → 0.98); each restart halves them.
pub const STEPS: [f64; Space::DIMS] = [3.0 * LN_2, 3.0 * LN_2, 3.0 * LN_2, 3.0 * LN_2, 3.0, 3.0 * LN_2];

impl Space {
    /// The number of coordinates.
    pub const DIMS: usize = 6;

    /// The coordinates of `g` (ξ1, ξ2, k, b0, δ > 0, 0 < α < 1).
    pub fn coords(&self, g: &AdrcGains) -> Vec<f64> {
        let omega = g.xi2.sqrt();
        vec![
            omega.ln(),
            (g.xi1 / (2.0 * omega)).ln(),
            (g.k / g.b0).ln(),
            g.b0.ln(),
            (g.alpha / (1.0 - g.alpha)).ln(),
            g.delta.ln(),
        ]
    }

    /// The gains at `x`; `None` when one is not a finite positive number.
    pub fn gains(&self, x: &[f64]) -> Option<AdrcGains> {
        let (omega, b0) = (x[0].exp(), x[3].exp());
        let g = AdrcGains {
            xi1: 2.0 * x[1].exp() * omega,
            xi2: omega * omega,
            k: x[2].exp() * b0,
            alpha: (1.0 / (1.0 + (-x[4]).exp())).clamp(ALPHA_EDGE, 1.0 - ALPHA_EDGE),
            delta: x[5].exp(),
            b0,
            ..self.base
        };
        let ok = [g.xi1, g.xi2, g.k, g.delta, g.b0].iter().all(|v| v.is_finite() && *v > 0.0);
        ok.then_some(g)
    }
}

/// Raised by the cost once the budget is spent: ends the argmin run it is in.
#[derive(Debug, thiserror::Error)]
#[error("the evaluation budget is spent")]
struct BudgetSpent;

/// What the search has found so far, shared by the cost, the observer and the restarts.
#[derive(Debug)]
pub struct Tracker {
    evaluations: AtomicUsize,
    iterations: AtomicU64,
    best: Mutex<(Vec<f64>, f64)>,
    started: Instant,
}

impl Tracker {
    /// A search starting at `x0`, whose score is `score0`.
    pub fn new(x0: Vec<f64>, score0: f64) -> Self {
        Self {
            evaluations: AtomicUsize::new(0),
            iterations: AtomicU64::new(0),
            best: Mutex::new((x0, score0)),
            started: Instant::now(),
        }
    }

    /// Closed-loop evaluations spent.
    pub fn evaluations(&self) -> usize {
        self.evaluations.load(Ordering::Relaxed)
    }

    /// Nelder–Mead iterations run, over all restarts.
    pub fn iterations(&self) -> u64 {
        self.iterations.load(Ordering::Relaxed)
    }

    /// The best point and its score.
    pub fn best(&self) -> (Vec<f64>, f64) {
        self.best.lock().expect("tracker lock").clone()
    }

    fn progress(&self, restart: usize) -> TuneProgress {
        TuneProgress {
            iteration: self.iterations(),
            evaluations: self.evaluations(),
            best: self.best().1,
            elapsed_s: self.started.elapsed().as_secs_f64(),
            restart,
        }
    }
}

/// The cost argmin minimises: the worst score of the gains at x over `plants`.
pub struct WorstCase<'a> {
    /// The closed loop (reference, period, saturation, schedule).
    pub setup: &'a SimSetup,
    /// The plants scored (the robust set, or the nominal alone).
    pub plants: &'a [(String, FinParams)],
    /// The coordinates.
    pub space: Space,
    /// rms or max.
    pub objective: Objective,
    /// The observer's penalty threshold, mm.
    pub observer_limit_mm: f64,
    /// The start of the scoring window, s.
    pub skip_s: f64,
    /// Threads the plants are scored on.
    pub threads: usize,
    /// Evaluations allowed.
    pub budget: usize,
    /// Shared progress.
    pub tracker: Arc<Tracker>,
}

impl CostFunction for WorstCase<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, x: &Vec<f64>) -> Result<f64, Error> {
        {
            let best = self.tracker.best.lock().expect("tracker lock");
            if best.0 == *x {
                return Ok(best.1); // a restart's first vertex: known, not re-simulated
            }
        }
        if self.tracker.evaluations.fetch_add(1, Ordering::Relaxed) >= self.budget {
            self.tracker.evaluations.fetch_sub(1, Ordering::Relaxed);
            return Err(Error::new(BudgetSpent));
        }
        let Some(gains) = self.space.gains(x) else { return Ok(f64::INFINITY) };
        let scores = score_all(self.setup, &gains, self.plants, self.skip_s, self.threads);
        let worst = scores.iter().map(|s| self.objective.penalised(s, self.observer_limit_mm)).fold(0.0, f64::max);
        let mut best = self.tracker.best.lock().expect("tracker lock");
        if worst < best.1 {
            *best = (x.clone(), worst);
        }
        Ok(worst)
    }
}

/// Sends a [`TuneProgress`] after every Nelder–Mead iteration to the caller's thread.
struct Reporter {
    tracker: Arc<Tracker>,
    tx: Sender<TuneProgress>,
    restart: usize,
}

impl Observe<IterState<Vec<f64>, (), (), (), (), f64>> for Reporter {
    fn observe_iter(&mut self, _state: &IterState<Vec<f64>, (), (), (), (), f64>, _kv: &KV) -> Result<(), Error> {
        self.tracker.iterations.fetch_add(1, Ordering::Relaxed);
        let _ = self.tx.send(self.tracker.progress(self.restart)); // a gone receiver: nobody listens
        Ok(())
    }
}

/// Restart policy: each Nelder–Mead run stops when the simplex's scores agree to
/// `SD_TOLERANCE` × the best score (argmin's `sd_tolerance`); the next run starts from the
/// best point with a fresh simplex whose steps are half the last one's. When the steps fall
/// under `MIN_SCALE` × [`STEPS`] (≈ 1.6 % in a gain) a new cycle starts at full steps if the
/// cycle found anything better, and the search ends if it did not, or when the budget is
/// spent.
const SD_TOLERANCE: f64 = 1e-3;
/// See [`SD_TOLERANCE`].
const MIN_SCALE: f64 = 1.0 / 128.0;

/// Runs restarted Nelder–Mead on `cost` from the tracker's best point until the budget is
/// spent or a cycle of restarts finds nothing better ([`SD_TOLERANCE`]), reporting on `tx`;
/// returns the number of runs started.
pub fn run(cost: &WorstCase<'_>, tx: &Sender<TuneProgress>) -> Result<usize, TuneError> {
    let tracker = &cost.tracker;
    let mut scale = 1.0;
    let mut runs = 0;
    let mut cycle_best = tracker.best().1;
    // argmin's Nelder–Mead unwraps the costs of its first simplex: a run starts only when the
    // budget still holds them (its first vertex is the best point, known without a simulation).
    while tracker.evaluations() + Space::DIMS <= cost.budget && scale >= MIN_SCALE {
        let (x0, best) = tracker.best();
        let mut simplex = vec![x0.clone()];
        for (i, step) in STEPS.iter().enumerate() {
            let mut v = x0.clone();
            v[i] += step * scale;
            simplex.push(v);
        }
        let tol = (SD_TOLERANCE * best).max(1e-9);
        let solver =
            NelderMead::new(simplex).with_sd_tolerance(tol).map_err(|e| TuneError::Optimizer(e.to_string()))?;
        let problem = WorstCase { tracker: Arc::clone(tracker), ..*cost };
        let reporter = Reporter { tracker: Arc::clone(tracker), tx: tx.clone(), restart: runs };
        runs += 1;
        let result = Executor::new(problem, solver)
            .configure(|s| s.max_iters(cost.budget as u64))
            .add_observer(reporter, ObserverMode::Always)
            .run();
        if let Err(e) = result {
            if e.downcast_ref::<BudgetSpent>().is_some() {
                break;
            }
            return Err(TuneError::Optimizer(e.to_string()));
        }
        scale *= 0.5;
        if scale < MIN_SCALE && tracker.best().1 < cycle_best {
            cycle_best = tracker.best().1;
            scale = 1.0;
        }
    }
    Ok(runs)
}
