//! `finstack sim`: the closed loop in one process, with no clock and no IPC
//! ([`crate::data::sim_dir`] writes its run directory). The controller,
//! valve mapping and plant are the very functions the processes of `finstack run` call.

use crate::config::Config;
use crate::model::adrc::Adrc;
use crate::model::cycle::control_cycle;
use crate::model::cycle::TrajectoryRow;
use crate::model::fin_model::FinPlant;
use crate::model::reference::Reference;
use crate::model::valve_channels::ValveChannels;

/// Simulates cycles k = 0..=round(duration_s/period_s) of the config's first fin (`[fin]
/// id`) and returns one row per cycle. `progress` is called with (k, last_k) every cycle.
pub fn simulate(cfg: &Config, progress: impl FnMut(u64, u64)) -> Vec<TrajectoryRow> {
    simulate_fin(cfg, cfg.fin.id, progress)
}

/// Simulates fin `id` of `cfg`: its own reference phase and plant noise
/// ([`Config::fin_reference`], [`Config::fin_plant`]); the fins of one stack never interact.
pub fn simulate_fin(cfg: &Config, id: u32, mut progress: impl FnMut(u64, u64)) -> Vec<TrajectoryRow> {
    let period_s = cfg.loop_.period_s;
    let last_k = cfg.loop_.last_k();
    let reference = Reference::new(&cfg.fin_reference(id));
    let mut ctl = Adrc::new(&cfg.controller, period_s);
    let mut plant = FinPlant::new(&cfg.fin_plant(id), period_s);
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
