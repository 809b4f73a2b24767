//! The fin model of DESIGN.md §4 (paper eqs. 1–5).

use finstack::{Config, FinModel, FinPlant, FnSpec, PlantConfig, ReferenceConfig, Wave};

/// Values are a few tens of mm computed in a handful of operations.
const EPS_MM: f64 = 1e-9;

fn cfg_with(theta_deg: f64, psi_deg: f64, s1: f64, s2: f64, s_mm: f64) -> PlantConfig {
    PlantConfig {
        s_mm,
        f_mm: FnSpec::constant(4.0),
        f_theta_deg: FnSpec::constant(theta_deg),
        f_psi_deg: FnSpec::constant(psi_deg),
        f_s1_mm: FnSpec::constant(s1),
        f_s2_mm: FnSpec::constant(s2),
        ..PlantConfig::default()
    }
}

#[test]
fn no_input_gives_the_disturbance_alone() {
    let m = FinModel::new(&PlantConfig::default().params());
    for i in 0..50 {
        let t = i as f64 * 0.2;
        assert_eq!(m.z_mm(0.0, t), m.f_mm(t));
    }
    // the paper's literal constant: f = 4 cos(0.8π)
    assert!((m.f_mm(3.0) - 4.0 * (0.8 * std::f64::consts::PI).cos()).abs() < EPS_MM);
}

#[test]
fn reversing_u_mirrors_the_deflection_about_f() {
    let m = FinModel::new(&PlantConfig::default().params());
    for i in 1..100 {
        let u = i as f64 * 0.05;
        let t = i as f64 * 0.1;
        let up = m.z_mm(u, t) - m.f_mm(t);
        let down = m.z_mm(-u, t) - m.f_mm(t);
        assert!((down + up).abs() < EPS_MM, "u={u}: {down} vs {up}");
    }
}

/// DESIGN.md §4: the direction is sign(u), so u > 0 bends the fin toward +z. Not for every
/// u: the kinematics fold over at large |u| (θ grows past 90°, ψ − θ past 180°) and z̄ falls
/// again. What the controller needs (a fixed b0 > 0, paper eq. 20) is that from u = 0 up to
/// the peak of z̄ the deflection is positive and rises with u, and that this range reaches
/// the paper's ±70 mm sine on both sides of f. Checked on the paper's sine scenario (Table 1,
/// the default config) over its whole run.
#[test]
fn positive_u_bends_toward_plus_z_rising_to_a_peak_beyond_the_paper_sine() {
    let cfg = Config::default();
    let m = FinModel::new(&cfg.plant.params());
    let ReferenceConfig::Sine { amplitude_mm, offset_mm, .. } = cfg.reference else {
        panic!("the default config is the paper's sine");
    };
    const DU_V: f64 = 1e-3; // input resolution of the walk, V
    for i in 0..=10 {
        let t = i as f64 * cfg.loop_.duration_s / 10.0;
        let z_bar = |u: f64| m.z_mm(u, t) - m.f_mm(t);
        // walk up from u = 0 while z̄ rises, to its peak (or the input limit)
        let (mut u, mut peak) = (0.0, 0.0);
        while u + DU_V <= cfg.controller.u_max_v && z_bar(u + DU_V) > peak {
            u += DU_V;
            peak = z_bar(u);
        }
        assert!(u > 0.0 && peak > 0.0, "t={t}: z̄ must rise from 0 for u > 0, z̄({DU_V}) = {}", z_bar(DU_V));
        // both extremes of the sine lie within f ± z̄_peak
        let f = m.f_mm(t);
        assert!(f + peak >= offset_mm + amplitude_mm, "t={t}: +z reaches {} (u = {u} V)", f + peak);
        assert!(f - peak <= offset_mm - amplitude_mm, "t={t}: −z reaches {} (u = {u} V)", f - peak);
    }
}

#[test]
fn a_straight_fin_bent_to_90_degrees_reaches_height_s() {
    // θ = 90°, ψ = 180° (no kink), no rod contraction: every branch gives z̄ = s.
    for s in [10.0, 17.5, 35.0, 52.5, 70.0, 90.0, 105.0] {
        let m = FinModel::new(&cfg_with(90.0, 0.0, 0.0, 0.0, s).params());
        assert!((m.z_mm(1.0, 0.0) - (4.0 + s)).abs() < EPS_MM, "s={s}");
    }
}

#[test]
fn a_hand_worked_point_on_each_branch() {
    // u = 0.5 V, f_θ = 60°/V → θ = 30°; f_ψ = −40°/V → ψ = 160°, ψ − θ = 130°;
    // f_s1 = −4 mm/V → s1 = −2; f_s2 = 6 mm/V → s2 = 3; L = 35.
    let (sin30, sin130) = (0.5, 130f64.to_radians().sin());
    let cases = [
        (20.0, (20.0 + (-2.0) * 20.0 / 35.0) * sin30),
        (50.0, (35.0 - 2.0) * sin30 + (50.0 - 35.0) * (1.0 + 3.0 / 35.0) * sin130),
        (105.0, (35.0 - 2.0) * sin30 + (105.0 - 35.0 + 3.0) * sin130),
    ];
    for (s, z_bar) in cases {
        let m = FinModel::new(&cfg_with(60.0, -40.0, -4.0, 6.0, s).params());
        assert!((m.z_mm(0.5, 0.0) - (4.0 + z_bar)).abs() < EPS_MM, "s={s}");
        assert!((m.z_mm(-0.5, 0.0) - (4.0 - z_bar)).abs() < EPS_MM, "s={s}");
    }
    // 105 mm: 16.5 + 73·0.766044… = 72.4212…
    let m = FinModel::new(&cfg_with(60.0, -40.0, -4.0, 6.0, 105.0).params());
    assert!((m.z_mm(0.5, 0.0) - 76.42122).abs() < 1e-4);
}

#[test]
fn z_is_continuous_where_the_branches_meet() {
    let m = FinModel::new(&cfg_with(40.0, -20.0, -3.5, -3.5, 105.0).params());
    for s_join in [35.0, 70.0] {
        for u in [0.3, 0.8, 1.4, -0.9] {
            let below = m.z_mm_at(s_join - 1e-9, u, 0.0);
            let at = m.z_mm_at(s_join, u, 0.0);
            assert!((below - at).abs() < 1e-6, "jump at s={s_join}, u={u}: {below} vs {at}");
        }
    }
}

#[test]
fn functions_follow_offset_amplitude_wave_omega_phase() {
    let spec = FnSpec { offset: 1.0, amplitude: 2.0, wave: Wave::Cos, omega_rad_s: 3.0, phase_rad: 0.5 };
    assert!((spec.eval(0.7) - (1.0 + 2.0 * (3.0f64 * 0.7 + 0.5).cos())).abs() < 1e-15);
}

#[test]
fn actuator_lag_is_the_exact_first_order_response() {
    let tau = 0.02;
    let h = 0.01;
    let cfg = PlantConfig { actuator_lag_s: tau, ..PlantConfig::default() };
    let mut plant = FinPlant::new(&cfg.params(), h);
    let mut expected = 0.0;
    for _ in 0..20 {
        let out = plant.advance(1.0);
        expected = 1.0 + (expected - 1.0) * (-h / tau).exp();
        assert!((out.u_eff_v - expected).abs() < 1e-15);
        assert_eq!(out.z_mm, plant.model().z_mm(expected, out.t_s));
    }
    // after 10 τ the lag has settled within e^-10
    assert!((expected - 1.0).abs() < 1e-4);
}

#[test]
fn the_static_plant_outputs_z_of_the_previous_input() {
    let mut plant = FinPlant::new(&PlantConfig::default().params(), 0.01);
    assert_eq!(plant.output().z_mm, plant.model().f_mm(0.0));
    let out = plant.advance(0.7);
    assert_eq!((out.k, out.u_eff_v), (1, 0.7));
    assert_eq!(out.z_mm, plant.model().z_mm(0.7, 0.01));
}

#[test]
fn noise_is_seeded_and_has_the_configured_spread() {
    let cfg = PlantConfig { noise_std_mm: 0.5, seed: 42, ..PlantConfig::default() };
    let draw = |cfg: &PlantConfig| {
        let mut p = FinPlant::new(&cfg.params(), 0.01);
        (0..4000).map(|_| p.advance(0.0)).map(|o| o.y_mm - o.z_mm).collect::<Vec<_>>()
    };
    let a = draw(&cfg);
    assert_eq!(a, draw(&cfg), "same seed, same noise");
    assert_ne!(a, draw(&PlantConfig { seed: 43, ..cfg.clone() }));
    let mean = a.iter().sum::<f64>() / a.len() as f64;
    let std = (a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
    // 4000 draws: the standard error of σ̂ is σ/√8000 ≈ 0.0056; allow 5×.
    assert!((std - 0.5).abs() < 0.03, "σ̂ = {std}");
    assert!(mean.abs() < 0.05, "mean = {mean}");
}

/// DESIGN.md §4: with `delay_s`, the measurement at t_k is the model's output at
/// t_k − delay_s, held between the model's steps: step k − ⌈delay_s/h⌉, and the first output
/// until that many steps have passed. The true position is not delayed.
#[test]
fn a_dead_time_publishes_the_output_of_ceil_delay_over_h_steps_before() {
    let h = 0.01;
    let lagged = PlantConfig { actuator_lag_s: 0.05, ..PlantConfig::default() };
    for (delay_s, steps) in [(0.03, 3usize), (0.025, 3), (0.01, 1), (0.0, 0)] {
        let mut now = FinPlant::new(&lagged.params(), h);
        let mut late = FinPlant::new(&PlantConfig { delay_s, ..lagged.clone() }.params(), h);
        assert_eq!(late.delay_steps(), steps, "delay_s = {delay_s}");
        let mut truth = vec![now.output().z_mm];
        assert_eq!(late.output().y_mm, truth[0]);
        for k in 1..200usize {
            let u = 8.0 * (k as f64 * 0.07).sin();
            let z = now.advance(u).z_mm;
            let out = late.advance(u);
            truth.push(z);
            assert_eq!(out.z_mm, z, "the true position is not delayed");
            assert_eq!(out.y_mm, truth[k.saturating_sub(steps)], "k = {k}, delay_s = {delay_s}");
        }
    }
    // A freerun emulator steps at its own rate: 20 ms is 20 of its 1 ms steps.
    assert_eq!(finstack::model::fin_model::delay_steps(0.02, 0.001), 20);
}
