//! The controller of DESIGN.md §5: Han's `fal` (paper eq. 21), the ESO discretisations
//! (eq. 9) and the control law (eq. 20).

use finstack::model::adrc::zoh_matrices;
use finstack::{fal, Adrc, ControllerConfig, Discretization, Eso};
use nalgebra::Matrix2;

/// Tolerance for comparisons of quantities of order 1 computed in a few operations.
const EPS: f64 = 1e-12;

#[test]
fn fal_is_linear_inside_delta_and_a_power_law_outside() {
    let (alpha, delta) = (0.75, 0.01);
    // inside: r / δ^(1−α)
    assert!((fal(0.005, alpha, delta) - 0.005 / 0.01f64.powf(0.25)).abs() < EPS);
    // outside: |r|^α sign(r)
    assert!((fal(16.0, alpha, delta) - 8.0).abs() < EPS); // 16^0.75 = 8
    assert!((fal(-16.0, alpha, delta) + 8.0).abs() < EPS);
    assert_eq!(fal(0.0, alpha, delta), 0.0);
}

#[test]
fn fal_is_continuous_at_delta() {
    for &(alpha, delta) in &[(0.75, 0.01), (0.5, 1.0), (0.25, 3.0)] {
        let below = fal(delta * (1.0 - 1e-12), alpha, delta);
        let at = fal(delta, alpha, delta);
        let above = fal(delta * (1.0 + 1e-12), alpha, delta);
        // δ^α both sides: the jump must vanish with the step (1e-12 relative)
        assert!((at - delta.powf(alpha)).abs() < 1e-12 * delta.powf(alpha).max(1.0));
        assert!((below - above).abs() < 1e-9 * delta.powf(alpha).max(1.0), "jump at δ={delta}");
    }
}

#[test]
fn fal_is_odd() {
    for i in -200..=200 {
        let r = i as f64 * 0.037;
        assert_eq!(fal(-r, 0.75, 0.01), -fal(r, 0.75, 0.01), "r={r}");
    }
}

#[test]
fn control_law_matches_eq_20_and_saturates() {
    let cfg = ControllerConfig::default();
    let mut ctl = Adrc::new(&cfg.gains(), 0.01);
    let s = ctl.step(10.0, 26.0); // r = 16, fal = 8, ẑ2 = 0
    assert!((s.u_v - cfg.k * 8.0 / cfg.b0).abs() < EPS);
    assert_eq!(s.r_mm, 16.0);
    let tiny = ControllerConfig { u_max_v: 0.01, ..cfg };
    let mut ctl = Adrc::new(&tiny.gains(), 0.01);
    assert_eq!(ctl.step(0.0, 1000.0).u_v, 0.01);
    assert_eq!(ctl.step(0.0, -1000.0).u_v, -0.01);
}

#[test]
fn euler_update_matches_eq_9_and_uses_the_clamped_u() {
    let cfg = ControllerConfig { u_max_v: 0.1, ..ControllerConfig::default() };
    let h = 0.01;
    let mut ctl = Adrc::new(&cfg.gains(), h);
    let s = ctl.step(2.0, 1000.0); // saturates at 0.1 V
    assert_eq!(s.u_v, 0.1);
    let e = 0.0 - 2.0;
    let z1 = 0.0 + h * (0.0 - cfg.xi1 * e + cfg.b0 * 0.1);
    let z2 = 0.0 + h * (-cfg.xi2 * e);
    assert_eq!(ctl.eso().z1_hat_mm(), z1);
    assert_eq!(ctl.eso().z2_hat(), z2);
}

#[test]
fn zoh_matrices_are_the_matrix_exponential() {
    // exp(M·h) to second order in h: Ad = I + A·h + A²·h²/2, Bd = (I·h + A·h²/2)·B. With
    // h = 1e-6 and |A| ~ 2000 the third-order remainder is ~|A|³h³/6 ≈ 1e-9 relative to 1,
    // so 1e-8 is a safe bound for Ad and (scaled by |B| = 8000) for Bd.
    let cfg = ControllerConfig::default();
    let h = 1e-6;
    let (ad, bd) = zoh_matrices(&cfg.gains(), h);
    let a = Matrix2::new(-cfg.xi1, 1.0, -cfg.xi2, 0.0);
    let b = Matrix2::new(cfg.b0, cfg.xi1, 0.0, cfg.xi2);
    let i = Matrix2::identity();
    let ad_expected = i + a * h + a * a * (h * h / 2.0);
    let bd_expected = (i * h + a * (h * h / 2.0)) * b;
    assert!((ad - ad_expected).abs().max() < 1e-8, "Ad {ad} vs {ad_expected}");
    assert!((bd - bd_expected).abs().max() < 1e-8 * cfg.b0 * h, "Bd {bd} vs {bd_expected}");
    // and the semigroup property on the homogeneous part: exp(2h) = exp(h)²
    let (ad2, _) = zoh_matrices(&cfg.gains(), 2e-3);
    let (ad1, _) = zoh_matrices(&cfg.gains(), 1e-3);
    assert!((ad2 - ad1 * ad1).abs().max() < 1e-12);
}

/// Runs the observer alone over 1 s of smooth inputs with period h, returns (ẑ1, ẑ2) at t = 1.
fn observe(d: Discretization, h: f64) -> (f64, f64) {
    let cfg = ControllerConfig { discretization: d, ..ControllerConfig::default() };
    let mut eso = Eso::new(&cfg.gains(), h);
    let n = (1.0 / h).round() as u64;
    for i in 0..n {
        let t = i as f64 * h;
        eso.update(0.001 * (3.0 * t).sin(), 10.0 * (2.0 * t).sin());
    }
    (eso.z1_hat_mm(), eso.z2_hat())
}

#[test]
fn euler_and_zoh_agree_as_the_period_shrinks() {
    let gap = |h| {
        let (e1, e2) = observe(Discretization::Euler, h);
        let (z1, z2) = observe(Discretization::Zoh, h);
        ((e1 - z1).abs(), (e2 - z2).abs())
    };
    let (g1_coarse, g2_coarse) = gap(1e-3);
    let (g1_fine, g2_fine) = gap(1e-5);
    // Euler is first order: 100× smaller h must shrink the gap by far more than 10×.
    assert!(g1_fine < g1_coarse / 10.0, "{g1_fine} vs {g1_coarse}");
    assert!(g2_fine < g2_coarse / 10.0, "{g2_fine} vs {g2_coarse}");
    // and in absolute terms it is small against signals of ~10 mm and ~100 mm/s
    assert!(g1_fine < 0.01 && g2_fine < 1.0, "{g1_fine} {g2_fine}");
}
