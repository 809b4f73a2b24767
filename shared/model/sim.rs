//! `finstack sim`: the closed loop in one process, with no clock and no IPC
//! (`finstack_data::sim_dir` writes its run directory; the config builds the [`SimSetup`]).
//! The controller, valve mapping and plant are the very functions the processes of
//! `finstack run` call.

use crate::adrc::Adrc;
use crate::cycle::control_cycle;
use crate::cycle::TrajectoryRow;
use crate::fin_model::FinPlant;
use crate::params::{AdrcGains, FinParams};
use crate::reference::Reference;
use crate::valve_channels::ValveChannels;

/// Everything one fin's closed loop depends on.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSetup {
    /// Sampling period h, s.
    pub period_s: f64,
    /// The last cycle: the loop runs k = 0..=last_k.
    pub last_k: u64,
    /// z_d(t).
    pub reference: Reference,
    /// The controller's gains.
    pub gains: AdrcGains,
    /// The fin (with its own noise seed).
    pub plant: FinParams,
    /// The valves' voltage limit, V.
    pub valve_max_v: f64,
}

/// Simulates cycles k = 0..=`last_k` and returns one row per cycle. `progress` is called with
/// (k, last_k) every cycle.
pub fn simulate(setup: &SimSetup, mut progress: impl FnMut(u64, u64)) -> Vec<TrajectoryRow> {
    let SimSetup { period_s, last_k, .. } = *setup;
    let mut ctl = Adrc::new(&setup.gains, period_s);
    let mut plant = FinPlant::new(&setup.plant, period_s);
    let mut y = plant.output();
    let mut rows = Vec::with_capacity(last_k as usize + 1);
    for k in 0..=last_k {
        let row = control_cycle(&mut ctl, &setup.reference, k, period_s, y.y_mm);
        rows.push(row);
        let applied = ValveChannels::from_command(row.u_v, setup.valve_max_v);
        y = plant.advance(applied.u_eff_v());
        progress(k, last_k);
    }
    rows
}
