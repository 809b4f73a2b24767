//! The tuner on a lab fin: the paper's plant with an 80 ms actuator lag, one period of dead
//! time and 0.1 mm of sensor noise, tracking the paper's 0.2 Hz 70 mm sine at 100 Hz for
//! 10 s. The paper's gains lose that sine by tens of mm (they were tuned on the static, delay
//! free model), so "wide margin" is stated against their own score on the same setup: a
//! tenth of it, which a search that only nudged the start would not reach.

use std::sync::OnceLock;

use finstack_model::reference::Reference;

use super::*;

/// The lab fin's closed loop over `seconds`, with the paper's gains.
fn lab_setup(seconds: f64) -> SimSetup {
    let plant = FinParams { actuator_lag_s: 0.08, delay_s: 0.01, noise_std_mm: 0.1, ..FinParams::default() };
    SimSetup {
        period_s: 0.01,
        last_k: (seconds / 0.01).round() as u64,
        reference: Reference::sine(70.0, 0.2, 0.0, 0.0),
        gains: AdrcGains::default(),
        plant,
        valve_max_v: 10.0,
        ramp_cycles: 0,
        schedule: Vec::new(),
    }
}

/// Standard errors of the size a fit of a few seconds of such a fin leaves.
fn lab_spread() -> PlantSpread {
    PlantSpread {
        f_mm: 0.5,
        f_theta_deg: 1.0,
        f_psi_deg: 1.0,
        f_s1_mm: 0.2,
        f_s2_mm: 0.2,
        correlations: None,
        map_band: None,
        sigmas: 2.0,
    }
}

fn lab_options(budget: usize) -> TuneOptions {
    TuneOptions { budget, threads: 2, spread: lab_spread(), ..TuneOptions::default() }
}

/// A search budget that fits a test: a few hundred closed-loop runs of 10 s per plant.
const TEST_BUDGET: usize = 120;

/// The robust rms tune of the lab fin, and every progress report it made (shared by tests).
fn lab_tune() -> &'static (TuneReport, Vec<TuneProgress>) {
    static TUNED: OnceLock<(TuneReport, Vec<TuneProgress>)> = OnceLock::new();
    TUNED.get_or_init(|| {
        let mut seen = Vec::new();
        let report = tune(&lab_setup(10.0), &lab_options(TEST_BUDGET), |p| seen.push(*p)).expect("tune");
        (report, seen)
    })
}

fn worst_of(g: &GainSet, objective: Objective) -> f64 {
    g.per_plant.iter().map(|s| objective.of(s)).fold(0.0, f64::max)
}

#[test]
fn tuning_beats_the_paper_gains_on_a_lagged_delayed_fin_by_a_wide_margin() {
    let (r, _) = lab_tune();
    assert!(r.improved, "{}", r.note);
    assert!(
        r.worst_after_rms_mm < 0.1 * r.worst_before_rms_mm,
        "worst {} vs {}",
        r.worst_after_rms_mm,
        r.worst_before_rms_mm
    );
    assert!(
        r.nominal_after_rms_mm < 0.1 * r.nominal_before_rms_mm,
        "nominal {} vs {}",
        r.nominal_after_rms_mm,
        r.nominal_before_rms_mm
    );
    assert!(r.after.score < r.before.score);
    // The search kept the observer on the measurement (its penalty is part of the score).
    for s in &r.after.per_plant {
        assert!(s.observer_max_mm <= r.after.score + DEFAULT_OBSERVER_LIMIT_MM, "{s:?}");
    }
}

#[test]
fn progress_is_reported_every_iteration_within_the_budget() {
    let (r, seen) = lab_tune();
    assert_eq!(seen.len() as u64, r.iterations, "one report per iteration");
    assert!(r.evaluations <= TEST_BUDGET && r.evaluations > search_dims());
    for (i, w) in seen.windows(2).enumerate() {
        assert_eq!(w[1].iteration, w[0].iteration + 1, "report {i}");
        assert!(w[1].evaluations >= w[0].evaluations && w[1].best <= w[0].best && w[1].elapsed_s >= w[0].elapsed_s);
    }
    let last = seen.last().expect("some iterations");
    assert!(last.best >= r.after.score - 1e-12 && last.best <= r.before.score);
    assert!(last.restart < r.restarts);
}

#[test]
fn the_worst_case_is_the_worst_member_and_the_tuned_gains_are_valid() {
    let (r, _) = lab_tune();
    let setup = lab_setup(10.0);
    let plants = robust_set(&setup.plant, &lab_spread(), setup.period_s);
    assert_eq!(r.plants, plants.iter().map(|(l, _)| l.clone()).collect::<Vec<_>>());
    assert_eq!(r.searched, r.plants);
    for g in [&r.before, &r.after] {
        assert_eq!(g.per_plant.len(), plants.len());
        assert_eq!(g.worst, worst_of(g, Objective::Rms));
        for s in &g.per_plant {
            assert!(g.worst >= s.rms_mm && g.score >= Objective::Rms.penalised(s, DEFAULT_OBSERVER_LIMIT_MM));
            assert!(!s.diverged && s.max_mm >= s.rms_mm);
        }
        assert_eq!(g.nominal, g.per_plant[0].rms_mm);
    }
    let t = r.after.gains;
    for v in [t.xi1, t.xi2, t.k, t.delta, t.b0] {
        assert!(v.is_finite() && v > 0.0, "{t:?}");
    }
    assert!(t.alpha > 0.0 && t.alpha < 1.0, "{t:?}");
    // `score` alone gives the same figures (on one thread or two: the runs are deterministic).
    let tuned = r.tuned(&setup.gains);
    assert_eq!((tuned.u_max_v, tuned.discretization), (setup.gains.u_max_v, setup.gains.discretization));
    let one = score(&setup, &tuned, &plants, &TuneOptions { threads: 1, ..lab_options(0) });
    assert_eq!(one, r.after.per_plant);
    assert_eq!(score(&setup, &tuned, &plants, &lab_options(0)), one);
}

#[test]
fn the_robust_set_moves_each_constant_with_a_standard_error_and_the_lag_and_delay() {
    let fitted = lab_setup(1.0).plant;
    let spread = PlantSpread {
        f_mm: 0.5,
        f_theta_deg: 0.0,
        f_psi_deg: 1.5,
        f_s1_mm: 0.0,
        f_s2_mm: 0.25,
        correlations: None,
        map_band: None,
        sigmas: 3.0,
    };
    let set = robust_set(&fitted, &spread, 0.01);
    let labels: Vec<&str> = set.iter().map(|(l, _)| l.as_str()).collect();
    let expected = [
        "nominal",
        "f +3σ",
        "f -3σ",
        "f_psi +3σ",
        "f_psi -3σ",
        "f_s2 +3σ",
        "f_s2 -3σ",
        "lag ×0.5",
        "lag ×2",
        "delay + 1 period",
    ];
    assert_eq!(labels, expected);
    assert_eq!(set[0].1, fitted);
    let moved = |i: usize| set[i].1;
    assert_eq!(moved(1).f_mm.offset, fitted.f_mm.offset + 3.0 * 0.5);
    assert_eq!(moved(2).f_mm.offset, fitted.f_mm.offset - 3.0 * 0.5);
    assert_eq!(moved(3).f_psi_deg.offset, fitted.f_psi_deg.offset + 3.0 * 1.5);
    assert_eq!(FinParams { f_psi_deg: fitted.f_psi_deg, ..moved(3) }, fitted, "only f_psi moved");
    assert_eq!(moved(6).f_s2_mm.offset, fitted.f_s2_mm.offset - 3.0 * 0.25);
    assert_eq!(
        (moved(7).actuator_lag_s, moved(8).actuator_lag_s),
        (0.5 * fitted.actuator_lag_s, 2.0 * fitted.actuator_lag_s)
    );
    assert_eq!(moved(9).delay_s, fitted.delay_s + 0.01);
    // A static fit and no standard errors: the nominal, one period of lag, one more of delay.
    let static_fin = FinParams { actuator_lag_s: 0.0, ..fitted };
    let set = robust_set(&static_fin, &PlantSpread::default(), 0.02);
    let labels: Vec<&str> = set.iter().map(|(l, _)| l.as_str()).collect();
    assert_eq!(labels, ["nominal", "lag = 1 period", "delay + 1 period"]);
    assert_eq!((set[1].1.actuator_lag_s, set[2].1.delay_s), (0.02, fitted.delay_s + 0.02));
    // With everything set: 1 + 2·5 + 2 + 1.
    assert_eq!(robust_set(&fitted, &lab_spread(), 0.01).len(), 14);
}

#[test]
fn a_budget_below_the_first_simplex_returns_the_start_unchanged() {
    let setup = lab_setup(3.0);
    for budget in [0, 1, search_dims() - 1] {
        let mut calls = 0;
        let r = tune(&setup, &lab_options(budget), |_| calls += 1).expect("tune");
        assert_eq!(r.after, r.before, "budget {budget}");
        assert_eq!(r.after.gains, TunedGains::from(&setup.gains));
        assert_eq!(r.tuned(&setup.gains), setup.gains);
        assert!(!r.improved && r.note.starts_with("no search"), "{}", r.note);
        assert_eq!((calls, r.evaluations, r.iterations), (0, 0, 0));
    }
}

#[test]
fn the_max_objective_tunes_the_worst_absolute_error() {
    let setup = lab_setup(6.0);
    let opts = TuneOptions { objective: Objective::Max, ..lab_options(60) };
    let r = tune(&setup, &opts, |_| {}).expect("tune");
    assert_eq!(r.objective, Objective::Max);
    assert_eq!(r.before.worst, worst_of(&r.before, Objective::Max));
    assert_eq!(r.after.worst, worst_of(&r.after, Objective::Max));
    assert!(r.after.worst < 0.5 * r.before.worst, "{} vs {}", r.after.worst, r.before.worst);
    assert!(r.after.score <= r.before.score);
    assert_eq!("MAX".parse::<Objective>(), Ok(Objective::Max));
    assert_eq!("rms".parse::<Objective>(), Ok(Objective::Rms));
    assert!("mean".parse::<Objective>().is_err());
    assert_eq!(Objective::Max.to_string(), "max");
}

#[test]
fn tuning_on_the_nominal_alone_leaves_the_worst_plant_behind() {
    let setup = lab_setup(6.0);
    let nominal_only = TuneOptions { robust: false, ..lab_options(80) };
    let n = tune(&setup, &nominal_only, |_| {}).expect("tune");
    let r = tune(&setup, &lab_options(80), |_| {}).expect("tune");
    assert_eq!(n.searched, [NOMINAL]);
    assert_eq!(n.plants, r.plants);
    assert_eq!(n.after.score, Objective::Rms.penalised(&n.after.per_plant[0], DEFAULT_OBSERVER_LIMIT_MM));
    assert!(n.improved && r.improved);
    // What robustness buys: the worst plant does better when it is searched on.
    assert!(r.after.worst < n.after.worst, "robust {} vs nominal-only {}", r.after.worst, n.after.worst);
}

#[test]
fn a_diverging_loop_scores_infinity() {
    let setup = lab_setup(3.0);
    // h·ξ1 = 30: the Euler observer's error grows ×29 a period and overflows.
    let wild = AdrcGains { xi1: 3000.0, ..setup.gains };
    let plants = [(NOMINAL.to_string(), setup.plant)];
    let s = &score(&setup, &wild, &plants, &lab_options(0))[0];
    assert!(s.diverged && s.rms_mm == f64::INFINITY && s.max_mm == f64::INFINITY, "{s:?}");
    assert_eq!(Objective::Rms.penalised(s, DEFAULT_OBSERVER_LIMIT_MM), f64::INFINITY);
}

#[test]
fn an_invalid_start_or_a_run_shorter_than_the_window_is_refused() {
    let mut setup = lab_setup(3.0);
    setup.gains.alpha = 1.5;
    assert!(matches!(tune(&setup, &lab_options(10), |_| {}), Err(TuneError::InvalidStart(_))));
    setup.gains = AdrcGains { b0: 0.0, ..AdrcGains::default() };
    assert!(matches!(tune(&setup, &lab_options(10), |_| {}), Err(TuneError::InvalidStart(_))));
    let short = lab_setup(0.5);
    let e = tune(&short, &lab_options(10), |_| {}).unwrap_err();
    assert_eq!(e, TuneError::NoWindow { end_s: 0.5, skip_s: 1.0 });
}
