//! The fit's tests: data from the real [`FinPlant`] (lag, delay and noise as the emulator
//! steps them), expectations from the parameters generated.

use std::f64::consts::PI;
use std::time::Instant;

use finstack_model::fin_model::{FinModel, FinPlant};
use finstack_model::params::{FinParams, FnSpec};

use super::*;

const PERIOD_S: f64 = 0.01;

/// The true plant of the tests: non-paper constants, lag 0.08 s, delay 2 periods.
fn truth(noise_std_mm: f64) -> FinParams {
    FinParams {
        s_mm: 105.0,
        l_mm: 35.0,
        actuator_lag_s: 0.08,
        delay_s: 0.02,
        noise_std_mm,
        seed: 7,
        f_mm: FnSpec::constant(-1.5),
        f_theta_deg: FnSpec::constant(30.0),
        f_psi_deg: FnSpec::constant(-25.0),
        f_s1_mm: FnSpec::constant(-2.0),
        f_s2_mm: FnSpec::constant(-4.0),
    }
}

/// A chirp 0.05 → 1.5 Hz over `duration_s`, amplitude 8 V.
fn chirp(duration_s: f64) -> impl Fn(f64) -> f64 {
    move |t| {
        let (f0, f1) = (0.05, 1.5);
        8.0 * (2.0 * PI * (f0 * t + (f1 - f0) * t * t / (2.0 * duration_s))).sin()
    }
}

/// A lockstep run: cycle k measures y_k at t_k, then applies u(t_k) from t_k on.
fn record(params: &FinParams, period_s: f64, duration_s: f64, u: impl Fn(f64) -> f64) -> FitInput {
    let n = (duration_s / period_s).round() as u64;
    let mut plant = FinPlant::new(params, period_s);
    let mut out = plant.output();
    let (mut applied, mut measured) = (Vec::with_capacity(n as usize), Vec::with_capacity(n as usize));
    for k in 0..n {
        let t = k as f64 * period_s;
        measured.push((t, out.y_mm));
        let uk = u(t);
        applied.push((t, uk));
        out = plant.advance(uk);
    }
    FitInput {
        applied,
        measured,
        s_mm: params.s_mm,
        l_mm: params.l_mm,
        period_s,
        u_max_v: 10.0,
        cycles: n,
        held_cycles: 0,
    }
}

fn fit_quiet(input: &FitInput, opts: &FitOptions) -> Result<FitReport, FitError> {
    fit(input, opts, |_| {})
}

/// The largest |z_fit(u) − z_true(u)| and its ratio to the reported band over the map.
fn map_error(report: &FitReport, truth: &FinParams) -> (f64, f64) {
    let model = FinModel::new(truth);
    let mut worst = (0.0f64, 0.0f64);
    for p in &report.static_map {
        let err = (p.z_mm - model.z_mm(p.u_v, 0.0)).abs();
        worst.0 = worst.0.max(err);
        worst.1 = worst.1.max(err / p.std_mm.expect("a band"));
    }
    worst
}

/// The predictor with the true parameters reproduces the emulator's noiseless output exactly
/// (d a whole number of periods), lag or not.
#[test]
fn fit_predict_reproduces_the_plant() {
    for (lag, delay) in [(0.08, 0.02), (0.0, 0.03), (0.05, 0.0)] {
        let params = FinParams { actuator_lag_s: lag, delay_s: delay, ..truth(0.0) };
        let input = record(&params, PERIOD_S, 5.0, chirp(5.0));
        let plant = FittedPlant {
            f_mm: -1.5,
            f_theta_deg: 30.0,
            f_psi_deg: -25.0,
            f_s1_mm: -2.0,
            f_s2_mm: -4.0,
            actuator_lag_s: lag,
            delay_s: delay,
            noise_std_mm: 0.0,
        };
        let times: Vec<f64> = input.measured.iter().map(|m| m.0).collect();
        let y = predict(&plant, 105.0, 35.0, &input.applied, &times);
        let worst = y.iter().zip(&input.measured).map(|(p, m)| (p - m.1).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-9, "lag {lag}, delay {delay}: predictor off the plant by {worst} mm");
        assert_eq!(plant.apply_to(&params), params, "apply_to round-trips the plant");
    }
}

/// A 40 s chirp with lag, delay and noise: the map, the lag, the delay and the noise recovered
/// within their reported uncertainty; the held-out tail predicted to the noise.
#[test]
fn fit_recovers_a_noisy_chirp() {
    let params = truth(0.1);
    let input = record(&params, PERIOD_S, 40.0, chirp(40.0));
    let started = Instant::now();
    let report = fit(&input, &FitOptions::default(), |line| eprintln!("{:>8.2?} fit: {line}", started.elapsed()))
        .expect("the chirp fits");
    eprintln!("fit of {} samples: {:.2?}", input.measured.len(), started.elapsed());
    let p = report.plant;
    let se = report.std_errors;
    eprintln!("plant {p:?}\nse {se:?}\nrms fit {} holdout {}", report.rms_fit_mm, report.rms_holdout_mm);
    eprintln!("winner {} same {} poorly {:#?}", report.winning_start, report.same_optimum, report.poorly_determined);
    let (err, ratio) = map_error(&report, &params);
    eprintln!("map error {err:.4} mm, {ratio:.2} bands, band {:?}", report.map_std_mm);
    assert!(ratio < 4.0 && err < 0.1, "map off by {err} mm = {ratio} of its band");
    let (lag_se, delay_se) = (se.actuator_lag_s.expect("lag se"), se.delay_s.expect("delay se"));
    assert!((p.actuator_lag_s - 0.08).abs() < 4.0 * lag_se, "lag {} ± {lag_se}", p.actuator_lag_s);
    assert!((p.delay_s - 0.02).abs() < (4.0 * delay_se).max(0.5 * PERIOD_S), "delay {} ± {delay_se}", p.delay_s);
    assert!((p.noise_std_mm - 0.1).abs() < 0.01, "noise {}", p.noise_std_mm);
    assert!(report.rms_holdout_mm < 0.15, "holdout rms {}", report.rms_holdout_mm);
    assert_eq!(report.n_fit + report.n_holdout, input.measured.len());
    assert!(report.same_optimum >= 1 && report.starts[report.winning_start].converged);
    assert_eq!(report.holdout_prediction.len(), report.n_holdout);
    fn serialisable<T: serde::Serialize>(_: &T) {}
    serialisable(&report);
}

/// Without noise the same run is recovered far tighter: the map to micrometres, the constants,
/// the lag and the delay to small fractions.
#[test]
fn fit_recovers_a_noiseless_chirp_tighter() {
    let params = truth(0.0);
    let input = record(&params, PERIOD_S, 40.0, chirp(40.0));
    let report = fit_quiet(&input, &FitOptions::default()).expect("the chirp fits");
    let p = report.plant;
    eprintln!("plant {p:?}\nrms fit {} holdout {}", report.rms_fit_mm, report.rms_holdout_mm);
    let (err, _) = map_error(&report, &params);
    assert!(err < 1e-3, "noiseless map off by {err} mm");
    assert!((p.actuator_lag_s - 0.08).abs() < 1e-4, "lag {}", p.actuator_lag_s);
    assert!((p.delay_s - 0.02).abs() < 1e-4, "delay {}", p.delay_s);
    for (got, want) in
        [(p.f_mm, -1.5), (p.f_theta_deg, 30.0), (p.f_psi_deg, -25.0), (p.f_s1_mm, -2.0), (p.f_s2_mm, -4.0)]
    {
        assert!((got - want).abs() < 1e-2 * want.abs(), "constant {got} for {want}");
    }
    assert!(report.rms_holdout_mm < 1e-3, "holdout rms {}", report.rms_holdout_mm);
}

/// The paper's static model (no lag) with a dead time of 3 periods: the lag is reported as
/// 0 and the delay lands on its plateau [3h, 4h), which the emulator runs as 3 steps.
#[test]
fn fit_recovers_a_static_plant() {
    let params = FinParams { actuator_lag_s: 0.0, delay_s: 0.03, ..truth(0.1) };
    let input = record(&params, PERIOD_S, 40.0, chirp(40.0));
    let report = fit_quiet(&input, &FitOptions::default()).expect("the chirp fits");
    let p = report.plant;
    eprintln!("plant {p:?}\nse {:?}\npoorly {:#?}", report.std_errors, report.poorly_determined);
    assert_eq!(p.actuator_lag_s, 0.0, "no lag");
    assert!(p.delay_s >= 0.03 - 1e-6 && p.delay_s < 0.04, "delay {} on the plateau of 3 periods", p.delay_s);
    assert_eq!(p.delay_for_period_s(PERIOD_S), 0.03);
    let (err, ratio) = map_error(&report, &params);
    assert!(ratio < 4.0 && err < 0.1, "map off by {err} mm = {ratio} of its band");
    assert!(report.rms_holdout_mm < 0.15, "holdout rms {}", report.rms_holdout_mm);
    assert!(report.poorly_determined.iter().any(|s| s.starts_with("actuator_lag_s")), "the static lag is explained");
}

/// A flat reference held: the applied u settles to one value after a transient to the limit.
#[test]
fn fit_refuses_a_flat_reference() {
    let input = record(&truth(0.1), PERIOD_S, 40.0, |t| 3.0 + 7.0 * (-t / 0.3).exp());
    match fit_quiet(&input, &FitOptions::default()) {
        Err(FitError::NarrowPositionRange { lo_mm, hi_mm, need_mm }) => assert!(hi_mm - lo_mm < need_mm),
        other => panic!("a flat reference must be refused for its positions, got {other:?}"),
    }
    // The voltage rule refuses it too, on its own.
    let voltages_only = FitOptions { min_position_span_mm: 0.0, ..FitOptions::default() };
    match fit_quiet(&input, &voltages_only) {
        Err(FitError::NarrowVoltageRange { span_v, need_v, .. }) => assert!(span_v < need_v),
        other => panic!("a flat reference must be refused for its range, got {other:?}"),
    }
}

/// A square wave spans the range but holds two levels only.
#[test]
fn fit_refuses_a_square_wave() {
    let input = record(&truth(0.1), PERIOD_S, 40.0, |t| if (t / 2.0).floor() as i64 % 2 == 0 { 8.0 } else { -8.0 });
    let err = fit_quiet(&input, &FitOptions::default()).expect_err("a square wave is refused");
    assert!(matches!(err, FitError::NarrowVoltageRange { .. }), "|u| = 8 throughout: {err}");
    let input = record(&truth(0.1), PERIOD_S, 40.0, |t| if (t / 2.0).floor() as i64 % 2 == 0 { 8.0 } else { 0.0 });
    match fit_quiet(&input, &FitOptions::default()) {
        Err(FitError::TooFewVoltageLevels { levels, need }) => assert!(levels == 2 && need == 5, "{levels} levels"),
        other => panic!("a two-level wave must be refused for its levels, got {other:?}"),
    }
}

/// Too short a run, a run the controller mostly held, and a run without states or voltages.
#[test]
fn fit_refuses_thin_or_missing_data() {
    let short = record(&truth(0.1), PERIOD_S, 2.5, chirp(2.5));
    match fit_quiet(&short, &FitOptions::default()) {
        Err(FitError::TooFewSamples { n_fit, n_holdout, .. }) => assert_eq!(n_fit + n_holdout, 250),
        other => panic!("250 samples must be too few, got {other:?}"),
    }
    let mut held = record(&truth(0.1), PERIOD_S, 40.0, chirp(40.0));
    held.held_cycles = held.cycles / 2 + 1;
    let err = fit_quiet(&held, &FitOptions::default()).expect_err("held most");
    assert!(matches!(err, FitError::ControllerHeld { .. }), "{err}");
    let mut no_states = held.clone();
    no_states.measured.clear();
    assert_eq!(fit_quiet(&no_states, &FitOptions::default()).unwrap_err(), FitError::NoMeasuredStates);
    let mut no_volts = held.clone();
    no_volts.applied.clear();
    assert_eq!(fit_quiet(&no_volts, &FitOptions::default()).unwrap_err(), FitError::NoAppliedVoltages);
    let text = err.to_string();
    assert!(text.contains("config/identify.toml") && !text.contains('\n'), "one paragraph naming the run: {text}");
}

/// Positions far beyond anything the model reaches (their squares overflow): no start ends
/// with a finite residual, and the fit refuses rather than report.
#[test]
fn fit_refuses_when_no_start_converges() {
    let mut input = record(&truth(0.1), PERIOD_S, 10.0, chirp(10.0));
    for m in &mut input.measured {
        m.1 *= 1e160;
    }
    let opts = FitOptions { starts: 2, lag_starts_s: vec![0.05], ..FitOptions::default() };
    let err = fit_quiet(&input, &opts).expect_err("no start converges");
    assert!(matches!(err, FitError::NotConverged { .. }), "{err}");
}

/// The fit's time on 10 min at 1 kHz (600 000 samples): printed, not asserted.
#[test]
#[ignore = "a timing: cargo test --release -p finstack-ident fit_timing -- --ignored --nocapture"]
fn fit_timing_of_a_long_fast_run() {
    let (period, duration) = (0.001, 600.0);
    let params = truth(0.1);
    let input = record(&params, period, duration, chirp(duration));
    let started = Instant::now();
    let report = fit(&input, &FitOptions::default(), |line| eprintln!("{:>8.2?} fit: {line}", started.elapsed()))
        .expect("the long chirp fits");
    eprintln!("fit of {} samples: {:.2?}; plant {:?}", input.measured.len(), started.elapsed(), report.plant);
    eprintln!("se {:?}; map error {:?}", report.std_errors, map_error(&report, &params));
}
