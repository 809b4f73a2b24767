//! `finstack sim`: the closed loop in one process, with no clock and no IPC. The controller,
//! valve mapping and plant are the very functions the processes of `finstack run` call.

use crate::config::Config;
use crate::data::trajectory::TrajectoryRow;
use crate::model::adrc::Adrc;
use crate::model::cycle::control_cycle;
use crate::model::fin_model::FinPlant;
use crate::model::reference::Reference;
use crate::model::valve::ValveChannels;

/// Simulates cycles k = 0..=round(duration_s/period_s) and returns one row per cycle.
/// `progress` is called with (k, last_k) every cycle.
pub fn simulate(cfg: &Config, mut progress: impl FnMut(u64, u64)) -> Vec<TrajectoryRow> {
    let period_s = cfg.loop_.period_s;
    let last_k = cfg.loop_.last_k();
    let reference = Reference::new(&cfg.reference);
    let mut ctl = Adrc::new(&cfg.controller, period_s);
    let mut plant = FinPlant::new(&cfg.plant, period_s);
    let mut y = plant.output();
    let mut rows = Vec::with_capacity(last_k as usize + 1);
    for k in 0..=last_k {
        let row = control_cycle(&mut ctl, &reference, k, period_s, y.y_mm);
        rows.push(row);
        let applied = ValveChannels::from_command(row.u_v, cfg.valve.max_v);
        y = plant.advance(applied.u_eff_v());
        progress(k, last_k);
    }
    rows
}

/// Simulates `cfg` and writes the run directory `out` (`config.toml`, `trajectory.csv`,
/// `summary.json`). Returns the summary.
pub fn run_sim_to_dir(
    cfg: &Config,
    out: &std::path::Path,
    progress: impl FnMut(u64, u64),
) -> std::io::Result<crate::data::summary::RunSummary> {
    use std::io::Write;
    let rows = simulate(cfg, progress);
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("config.toml"), cfg.to_toml_string())?;
    let mut w = std::io::BufWriter::new(std::fs::File::create(out.join("trajectory.csv"))?);
    crate::data::trajectory::write_trajectory(&mut w, &rows)?;
    w.flush()?;
    let steps = Reference::new(&cfg.reference).steps();
    let summary = crate::data::summary::RunSummary {
        name: cfg.name.clone(),
        kind: "sim".into(),
        cycles: rows.len() as u64,
        tracking: crate::model::metrics::TrackingFigures::compute(&rows, &steps),
        sections: Default::default(),
    };
    summary.write(&out.join("summary.json"))?;
    Ok(summary)
}
