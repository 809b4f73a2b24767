//! The paper's claims (DESIGN.md §5), reproduced by the real `finstack sim` binary on
//! `config/paper-sine.toml` (Table 1) and `config/paper-step.toml` (Table 2).
//!
//! Thresholds are the paper's own (|r| < 5 mm after 1 s, response < 0.5 s), plus the issue's
//! "little overshoot" = < 1 mm and "steady-state error → 0" = < 0.01 mm.

use std::path::{Path, PathBuf};
use std::process::Command;

use finstack::{read_trajectory, RunSummary, TRAJECTORY_HEADER};

fn config_path(config: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config").join(config)
}

/// The loop settings of one of the repository's configs.
fn loop_of(config: &str) -> finstack::config::LoopConfig {
    finstack::Config::load(Some(&config_path(config))).unwrap().loop_
}

fn sim(config: &str, out: &Path) -> RunSummary {
    let cfg = config_path(config);
    let status = Command::new(env!("CARGO_BIN_EXE_finstack"))
        .args(["sim", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(out)
        .output()
        .expect("runs finstack");
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    RunSummary::read(&out.join("summary.json")).unwrap()
}

#[test]
fn sine_tracks_within_5_mm_after_the_first_second() {
    let dir = tempfile::tempdir().unwrap();
    let s = sim("paper-sine.toml", dir.path());
    // one cycle per k = 0..=duration_s / period_s (10 s at 100 Hz: 1001)
    let lp = loop_of("paper-sine.toml");
    assert_eq!(s.cycles, lp.cycles());
    assert!(s.tracking.max_abs_error_after_1s_mm < 5.0, "{:?}", s.tracking);
    assert!(s.tracking.max_abs_observer_error_after_1s_mm < 5.0, "ẑ1 must follow z: {:?}", s.tracking);
    // the trajectory file has the contract's header and one row per cycle
    let text = std::fs::read_to_string(dir.path().join("trajectory.csv")).unwrap();
    assert_eq!(text.lines().next(), Some(TRAJECTORY_HEADER));
    let rows = read_trajectory(text.as_bytes()).unwrap();
    assert_eq!(rows.len() as u64, lp.cycles());
    assert!(rows.iter().enumerate().all(|(i, r)| r.k == i as u64 && r.t_s == i as f64 * lp.period_s));
    // and it really swings both ways (the |u|/sign(u) reading of eq. 1)
    let (lo, hi) = rows.iter().fold((0.0f64, 0.0f64), |(lo, hi), r| (lo.min(r.y_mm), hi.max(r.y_mm)));
    assert!(lo < -65.0 && hi > 65.0, "z range {lo}..{hi}");
}

#[test]
fn steps_respond_within_half_a_second_without_overshoot() {
    let dir = tempfile::tempdir().unwrap();
    let s = sim("paper-step.toml", dir.path());
    // one cycle per k = 0..=duration_s / period_s (9 s at 100 Hz: 901)
    assert_eq!(s.cycles, loop_of("paper-step.toml").cycles());
    let targets: Vec<f64> = s.tracking.steps.iter().map(|st| st.target_mm).collect();
    assert_eq!(targets, [35.0, 70.0, 55.0]);
    for st in &s.tracking.steps {
        let rt = st.response_time_s.expect("settles");
        assert!(rt < 0.5, "{st:?}");
        assert!(st.overshoot_mm < 1.0, "{st:?}");
        assert!(st.steady_state_error_mm < 0.01, "{st:?}");
    }
}

#[test]
fn sim_output_is_reproducible_byte_for_byte() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    sim("paper-sine.toml", a.path());
    sim("paper-sine.toml", b.path());
    let read = |d: &Path| std::fs::read(d.join("trajectory.csv")).unwrap();
    assert_eq!(read(a.path()), read(b.path()));
}

#[test]
fn an_invalid_config_exits_2_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[controller]\nalpha = 1.5\n").unwrap();
    let out = dir.path().join("run");
    let res = Command::new(env!("CARGO_BIN_EXE_finstack"))
        .args(["sim", "--config"])
        .arg(&bad)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(res.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(stderr.contains("controller.alpha = 1.5: must satisfy 0 < alpha < 1"), "{stderr}");
    assert!(!out.exists());
    let check = Command::new(env!("CARGO_BIN_EXE_finstack")).args(["check", "--config"]).arg(&bad).output().unwrap();
    assert_eq!(check.status.code(), Some(2));
}

#[test]
fn cycles_without_a_measurement_never_make_the_tracking_figures_nan() {
    let cfg = finstack::Config::default();
    let mut rows = finstack::simulate(&cfg.sim_setup(cfg.fin.id), |_, _| {});
    let after_1s = rows.iter().filter(|r| r.t_s >= 1.0).count() as u64;
    let clean = finstack::TrackingFigures::compute(&rows, &[]);
    // a held stretch with no state at all: y and r are NaN there
    let held: Vec<usize> = (0..rows.len()).filter(|&i| rows[i].t_s >= 2.0 && rows[i].t_s < 2.5).collect();
    for &i in &held {
        rows[i].y_mm = f64::NAN;
        rows[i].r_mm = f64::NAN;
    }
    let f = finstack::TrackingFigures::compute(&rows, &[]);
    assert!(f.rms_error_after_1s_mm.is_finite() && f.max_abs_error_after_1s_mm.is_finite(), "{f:?}");
    assert!(f.max_abs_error_after_1s_mm <= clean.max_abs_error_after_1s_mm);
    assert_eq!(f.cycles_after_1s, Some(after_1s));
    assert_eq!(f.measured_cycles_after_1s, after_1s - held.len() as u64);
}
