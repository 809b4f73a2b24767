//! A lab's fin identified and its gains tuned (docs/identify.md, issue 37): `finstack fit` on
//! a run of a fin that is not the paper's, `finstack tune` on the fitted twin, and the loop
//! end to end through the device simulator.
//!
//! Every expected value comes from the configs the tests write: the true static map z(u) is
//! the config's `[plant]` evaluated with the model's own `FinModel`, the true lag and delay are
//! the config's. The tolerances are wide multiples of what the fit itself reports (its
//! standard errors) or of the configured noise, and each check would fail on a fit that
//! returned the paper's fin or a lag of zero.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use finstack::config::Config;
use finstack::{FinModel, RunSummary};

use crate::common::device::{free_port, Sim, TIMEOUT_MS};
use crate::common::*;

/// A lab fin that is not the paper's: other model constants (f_θ 30 against the paper's
/// 38.0 deg/V, and so on), an 80 ms valve lag, 0.1 mm sensor noise. `delay_s` is added by the
/// emulator tests (the device's delay is its own: the driver's read lead).
const LAB_PLANT: &str = "[plant]\nactuator_lag_s = 0.08\nnoise_std_mm = 0.1\nseed = 7\n\
    f_mm = { offset = -1.5 }\nf_theta_deg = { offset = 30.0 }\nf_psi_deg = { offset = -25.0 }\n\
    f_s1_mm = { offset = -2.0 }\nf_s2_mm = { offset = -4.0 }\n";

/// The identification chirp of config/identify.toml, shortened to `duration_s`.
fn chirp(duration_s: f64) -> String {
    format!(
        "[loop]\nduration_s = {duration_s}\n[reference]\nkind = \"chirp\"\namplitude_mm = 40.0\nf0_hz = 0.1\nf1_hz = 1.5\n"
    )
}

/// `finstack fit RUN_DIR` (plus `args`), its exit code, stdout and stderr.
fn fit(run: &Path, args: &[&str]) -> (Option<i32>, String, String) {
    let out = finstack(&["fit"]).arg(run).args(args).output().unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// The largest |z_fitted(u) − z_true(u)| over the fit's static map (the applied |u| range),
/// with the true map the config's `[plant]`.
fn map_error_mm(fit: &serde_json::Value, truth: &Config) -> f64 {
    let model = FinModel::new(&truth.plant.params());
    let map = fit["fit"]["static_map"].as_array().expect("fit.json has the static map");
    assert!(map.len() > 10, "{map:?}");
    map.iter()
        .map(|p| (p["z_mm"].as_f64().unwrap() - model.z_mm(p["u_v"].as_f64().unwrap(), 0.0)).abs())
        .fold(0.0, f64::max)
}

/// Checks a fit of `truth`'s fin: the static map, the lag and the delay close to the truth,
/// and a held-out prediction close to the noise. `delay_s` is the dead time the controller
/// saw (the config's, or the device's read lead); `delay_slack_s` what the timing of the
/// measurements can leave unresolved on top of the fit's own standard error.
fn assert_recovers(fit: &serde_json::Value, truth: &Config, delay_s: f64, delay_slack_s: f64) {
    let f = &fit["fit"];
    let (plant, se) = (&f["plant"], &f["std_errors"]);
    let noise = truth.plant.noise_std_mm;
    // The map: within 5 noise σ anywhere over the applied range (the paper's map is 2–9 mm
    // away from this fin's over that range, so a fit that did not move fails).
    let err = map_error_mm(fit, truth);
    assert!(err < 5.0 * noise, "static map off by {err} mm: {f}");
    let lag = plant["actuator_lag_s"].as_f64().unwrap();
    let lag_se = se["actuator_lag_s"].as_f64().unwrap();
    assert!(lag_se.is_finite() && lag_se > 0.0, "{se}");
    let lag_true = truth.plant.actuator_lag_s;
    assert!((lag - lag_true).abs() <= 4.0 * lag_se + 0.05 * lag_true, "lag {lag} ± {lag_se} against {lag_true}");
    let delay = plant["delay_s"].as_f64().unwrap();
    let delay_se = se["delay_s"].as_f64().unwrap_or(0.0);
    assert!(
        (delay - delay_s).abs() <= 4.0 * delay_se + delay_slack_s,
        "delay {delay} ± {delay_se} against {delay_s} (slack {delay_slack_s})"
    );
    let held_out = f["rms_holdout_mm"].as_f64().unwrap();
    assert!(held_out < 2.0 * noise + 0.05, "held-out rms {held_out} mm with noise {noise} mm");
    let fitted_noise = plant["noise_std_mm"].as_f64().unwrap();
    assert!((fitted_noise - noise).abs() < 0.5 * noise + 0.05, "noise {fitted_noise} against {noise}");
}

/// Two fins in one stack, so `--fin` picks each one's recording: both are the lab fin (fin 1's
/// noise has a seed of its own, `Config::fin_plant`).
#[test]
fn fit_recovers_the_map_lag_and_delay_of_each_fin_of_an_emulated_run() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let text = format!("{}[fins]\ncount = 2\n{LAB_PLANT}delay_s = 0.02\n", chirp(30.0));
    let cfg_path = write_cfg(dir.path(), "labfin", &text);
    let truth = Config::load(Some(&cfg_path)).unwrap();
    let run = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg_path, &run, &prefix("idf")));
    for fin in truth.fin_ids() {
        let (code, stdout, stderr) = fit(&run, &["--fin", &fin.to_string()]);
        assert_eq!(code, Some(0), "{stdout}{stderr}");
        let out = run.join("fit").join(format!("fin-{fin}"));
        let report = json(&out.join("fit.json"));
        assert_eq!(report["fin"], fin);
        // Lockstep: the model clock is exact, so the delay is resolved to its standard error.
        assert_recovers(&report, &truth, truth.plant.delay_s, 0.002);
        assert_eq!(report["data"]["clock"], "model");
        for f in ["fit.svg", "fit.png", "fit-map.svg", "fit-map.png"] {
            assert!(std::fs::metadata(out.join(f)).unwrap().len() > 1000, "{f}");
        }
        // The fitted config is the run's own with the fitted [plant]; `finstack check` accepts it.
        let fitted = out.join("fitted.toml");
        run_ok(finstack(&["check", "--config"]).arg(&fitted));
        let fitted = Config::load(Some(&fitted)).unwrap();
        assert_eq!(fitted.controller, truth.controller);
        // Its delay is the fitted one on the lockstep emulator's grid of whole periods.
        let (fitted_delay, h) = (report["fit"]["plant"]["delay_s"].as_f64().unwrap(), truth.loop_.period_s);
        assert_eq!(fitted.plant.delay_s, (fitted_delay / h).round() * h);
        assert!(stdout.contains("fitted.toml"), "the summary names what it wrote: {stdout}");
    }
    // A fin the run does not have is refused by name.
    let (code, _, stderr) = fit(&run, &["--fin", "7"]);
    assert_eq!(code, Some(1));
    assert!(stderr.contains("fin 7"), "{stderr}");
}

#[test]
fn fit_refuses_a_flat_reference_by_name_and_writes_nothing() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // The paper's fin, which the paper's gains settle on a step within half a second (a lagged
    // fin would ring around it, and a ringing fin is excitation the fit can use).
    let held = "[loop]\nduration_s = 6.0\n[reference]\nkind = \"steps\"\nsteps = [[0.0, 20.0]]\n";
    let cfg_path = write_cfg(dir.path(), "flat", &format!("{held}[plant]\nnoise_std_mm = 0.1\n"));
    let run = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg_path, &run, &prefix("idr")));
    let (code, stdout, stderr) = fit(&run, &[]);
    assert_eq!(code, Some(1), "{stdout}{stderr}");
    assert!(stderr.contains("|u|") && stderr.contains("identify.toml"), "names the rule and the run to make: {stderr}");
    assert!(!run.join("fit").join("fitted.toml").exists(), "a refused fit writes no config");
    // A directory that is not a run is refused too, with its path.
    let (code, _, stderr) = fit(dir.path(), &[]);
    assert_ne!(code, Some(0));
    assert!(stderr.contains("config.toml"), "{stderr}");
}

/// `finstack tune` on `cfg` (its plant from `plant`, when given) with a small budget;
/// returns (tuned config, tune.json).
fn tune(cfg: &Path, plant: Option<&Path>, budget: u32) -> (PathBuf, serde_json::Value) {
    let out = cfg.with_file_name("tuned.toml");
    let mut cmd = finstack(&["tune", "--budget", &budget.to_string(), "--config"]);
    cmd.arg(cfg).arg("--out").arg(&out);
    if let Some(p) = plant {
        cmd.arg("--plant").arg(p);
    }
    let res = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(res.status.success(), "tune: {}{stderr}", String::from_utf8_lossy(&res.stdout));
    assert!(!stderr.is_empty(), "tune shows its progress on stderr");
    (out.clone(), json(&out.with_file_name("tune.json")))
}

#[test]
fn tune_beats_the_paper_gains_on_a_lagged_delayed_fin_and_a_running_stack_takes_its_set_line() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "lagged", &format!("[loop]\nduration_s = 12.0\n{LAB_PLANT}delay_s = 0.01\n"));
    let (tuned, report) = tune(&cfg_path, None, 60);
    let t = &report["tune"];
    let (before, after) = (t["before"]["worst"].as_f64().unwrap(), t["after"]["worst"].as_f64().unwrap());
    assert!(after < 0.5 * before, "tuned worst {after} mm against the paper gains' {before} mm");
    run_ok(finstack(&["check", "--config"]).arg(&tuned));
    let tuned_cfg = Config::load(Some(&tuned)).unwrap();
    assert_ne!(tuned_cfg.controller.gains(), Config::load(Some(&cfg_path)).unwrap().controller.gains());

    // The printed line, as a lab pastes it (plus the stack's prefix and config), is accepted
    // by a running stack and shows up on /fin/0/params with the tuned values.
    let line = report["set_line"].as_str().unwrap();
    let assignments: Vec<&str> = line.split_whitespace().filter(|w| w.contains('=')).collect();
    assert_eq!(assignments.len(), 6, "{line}");
    let pfx = prefix("tset");
    let out = dir.path().join("run");
    let running = write_cfg(dir.path(), "running", "[loop]\nduration_s = 6.0\n");
    let mut stack = Guard(run_cmd(&running, &out, &pfx).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));
    let set = finstack(&["set", "--ipc-prefix", &pfx, "--timeout-ms", "10000", "--fin", "0", "--config"])
        .arg(&running)
        .args(&assignments)
        .output()
        .unwrap();
    assert!(set.status.success(), "{line}: {}", String::from_utf8_lossy(&set.stderr));
    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());
    let params = topic(&mcap_messages(&out.join("recording.mcap")), "params");
    let tuned_k = tuned_cfg.controller.k;
    assert!(
        params.iter().any(|p| p["to"].as_f64() == Some(tuned_k) && p["origin"].as_u64() == Some(2)),
        "controller.k = {tuned_k} on /fin/0/params: {params:?}"
    );
}

/// The rms tracking error after the first second of a run.
fn rms_after_1s(out: &Path) -> f64 {
    RunSummary::read(&out.join("summary.json")).unwrap().tracking.rms_error_after_1s_mm
}

/// A config of the embedded default (the paper's sine and gains) with `body`'s tables, on
/// the simulated device at `port`.
fn device_cfg(dir: &Path, name: &str, port: u16, body: &str) -> PathBuf {
    let hardware = format!("[hardware]\naddress = \"127.0.0.1:{port}\"\ntimeout_ms = {TIMEOUT_MS}\n");
    write_cfg(dir, name, &format!("{body}{hardware}"))
}

/// Issue 37's loop, end to end, on a device that is not the paper's fin: the identification
/// run through the Modbus simulator, fit, tune on the fitted twin, then the same device
/// tracking the paper's sine with the tuned gains and with the paper's.
#[test]
fn identify_fit_and_tune_a_device_fin_then_track_it_better_than_the_paper_gains() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let id_cfg = device_cfg(dir.path(), "labid", port, &format!("{}{LAB_PLANT}", chirp(30.0)));
    let truth = Config::load(Some(&id_cfg)).unwrap();
    let sim = Sim::start(&id_cfg, None, &dir.path().join("sim.log"));
    let hw = |cfg: &Path, out: &Path, tag: &str| {
        let mut cmd = finstack(&["run", "--quiet", "--no-report", "--plant", "hardware", "--ipc-prefix"]);
        cmd.arg(prefix(tag)).arg("--config").arg(cfg).arg("--out").arg(out);
        run_ok(&mut cmd);
    };
    let id_run = dir.path().join("identify");
    hw(&id_cfg, &id_run, "e2i");
    let (code, stdout, stderr) = fit(&id_run, &[]);
    assert_eq!(code, Some(0), "{stdout}{stderr}");
    let report = json(&id_run.join("fit").join("fit.json"));
    assert_eq!(report["data"]["source"], "hardware");
    // The controller sees each reading one read lead after the device took it (the
    // simulator answers within a millisecond): that is the dead time the twin needs.
    let lead_s = RunSummary::read(&id_run.join("summary.json")).unwrap().hardware.unwrap().read_lead_ns as f64 / 1e9;
    assert_recovers(&report, &truth, lead_s, 0.003);

    // Tuned on the paper's sine (the embedded default), the fitted twin as its plant.
    let sine = "[loop]\nduration_s = 10.0\n";
    let operating = write_cfg(dir.path(), "operating", sine);
    let (tuned, _) = tune(&operating, Some(&id_run.join("fit").join("fitted.toml")), 200);
    let g = Config::load(Some(&tuned)).unwrap().controller;
    let controller = format!(
        "[controller]\nxi1 = {}\nxi2 = {}\nk = {}\nalpha = {}\ndelta = {}\nb0 = {}\n",
        g.xi1, g.xi2, g.k, g.alpha, g.delta, g.b0
    );
    // The same device on the paper's sine: the paper's gains, then the tuned ones.
    let (paper_run, tuned_run) = (dir.path().join("paper"), dir.path().join("tuned"));
    hw(&device_cfg(dir.path(), "paper", port, &format!("{sine}{LAB_PLANT}")), &paper_run, "e2p");
    hw(&device_cfg(dir.path(), "tuned", port, &format!("{sine}{controller}{LAB_PLANT}")), &tuned_run, "e2t");
    drop(sim);
    let (paper, tuned) = (rms_after_1s(&paper_run), rms_after_1s(&tuned_run));
    assert!(tuned < 0.5 * paper, "on the device: tuned {tuned} mm rms against the paper gains' {paper} mm");
}
