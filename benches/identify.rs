//! `finstack fit` and `finstack tune` timed (issue 37): the fit of a 40 s, 100 Hz recording
//! and of a 10 min, 1 kHz one (one core: the fit is sequential), and the tune of a 40 s,
//! 100 Hz lab fin with the default budget on every core. The recordings are the closed loop
//! of config/identify.toml's chirp on a lab fin that is not the paper's (other constants, an
//! 80 ms lag, a 20 ms dead time, 0.1 mm noise), simulated in process: what a lockstep run of
//! the same config records, without the minutes a real run takes. Setup is not timed; each
//! case prints one line with its wall time, and the fit's figures so a wrong fit is seen.
//!
//! `cargo bench --bench identify` (release build; `-- fit` or `-- tune` runs one half).

use std::time::Instant;

use finstack::config::Config;
use finstack::ident::fit::{fit, FitInput, FitOptions};
use finstack::ident::tune::{tune, TuneOptions};
use finstack::model::sim::simulate;
use finstack::model::valve_channels::ValveChannels;

/// The lab fin: the Modbus fin, in the emulator's terms.
const LAB_PLANT: &str = "[plant]\nactuator_lag_s = 0.08\ndelay_s = 0.02\nnoise_std_mm = 0.1\nseed = 7\n\
    f_mm = { offset = -1.5 }\nf_theta_deg = { offset = 30.0 }\nf_psi_deg = { offset = -25.0 }\n\
    f_s1_mm = { offset = -2.0 }\nf_s2_mm = { offset = -4.0 }\n";

/// config/identify.toml with the lab fin, at `period_s` for `duration_s`.
fn identify_config(period_s: f64, duration_s: f64) -> Config {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/identify.toml")).unwrap();
    let text = text.split("[plant]").next().unwrap().replace("period_s = 0.01", &format!("period_s = {period_s}"));
    let text = text.replace("duration_s = 40.0", &format!("duration_s = {duration_s}"));
    Config::from_toml_str(&format!("{text}{LAB_PLANT}")).unwrap()
}

/// What a lockstep run of `cfg` records for the fit: the applied voltage from each t_k, and
/// y_k at t_k.
fn recording(cfg: &Config) -> FitInput {
    let setup = cfg.sim_setup(cfg.fin.id);
    let rows = simulate(&setup, |_, _| {});
    let applied =
        rows.iter().map(|r| (r.t_s, ValveChannels::from_command(r.u_v, setup.valve_max_v).u_eff_v())).collect();
    FitInput {
        applied,
        measured: rows.iter().map(|r| (r.t_s, r.y_mm)).collect(),
        s_mm: cfg.plant.s_mm,
        l_mm: cfg.plant.l_mm,
        period_s: cfg.loop_.period_s,
        u_max_v: cfg.valve.max_v,
        cycles: rows.len() as u64,
        held_cycles: 0,
    }
}

fn bench_fit(label: &str, period_s: f64, duration_s: f64) {
    let cfg = identify_config(period_s, duration_s);
    let input = recording(&cfg);
    let t = Instant::now();
    let r = fit(&input, &FitOptions::default(), |_| {}).expect("the lab fin's chirp identifies it");
    let wall = t.elapsed().as_secs_f64();
    println!(
        "fit {label}: {} samples in {wall:.2} s; lag {:.4} s (true 0.08), delay {:.4} s (true 0.02), held-out rms {:.3} mm",
        input.measured.len(),
        r.plant.actuator_lag_s,
        r.plant.delay_s,
        r.rms_holdout_mm
    );
}

fn bench_tune() {
    let cfg = identify_config(0.01, 40.0);
    let input = recording(&cfg);
    let fitted = fit(&input, &FitOptions::default(), |_| {}).unwrap();
    // Tuned on the paper's sine (the embedded default's reference), the fitted plant with its
    // standard errors, as `finstack tune --config … --plant fitted.toml` does.
    let mut operating = Config::from_toml_str("[loop]\nduration_s = 40.0\n").unwrap();
    operating.plant = cfg.plant.with_params(&fitted.plant.apply_to(&cfg.plant.params()));
    operating.plant.delay_s = fitted.plant.delay_for_period_s(0.01);
    let spread = finstack::ident::tune::PlantSpread::from_fit(&fitted);
    let opts = TuneOptions { spread, ..TuneOptions::default() };
    let t = Instant::now();
    let r = tune(&operating.sim_setup(operating.fin.id), &opts, |_| {}).unwrap();
    println!(
        "tune 40 s at 100 Hz, budget {}, {} threads: {} evaluations in {:.2} s; worst {:.3} → {:.3} mm, nominal {:.3} → {:.3} mm rms",
        opts.budget,
        r.threads,
        r.evaluations,
        t.elapsed().as_secs_f64(),
        r.before.worst,
        r.after.worst,
        r.nominal_before_rms_mm,
        r.nominal_after_rms_mm
    );
}

fn main() {
    let filter: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let wants = |name: &str| filter.is_empty() || filter.iter().any(|f| name.contains(f.as_str()));
    if wants("fit") {
        bench_fit("40 s at 100 Hz", 0.01, 40.0);
        bench_fit("10 min at 1 kHz", 0.001, 600.0);
    }
    if wants("tune") {
        bench_tune();
    }
}
