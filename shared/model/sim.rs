//! `finstack sim`: the closed loop in one process, with no clock and no IPC
//! (`finstack_data::sim_dir` writes its run directory; the config builds the [`SimSetup`]).
//! The controller, valve mapping and plant are the very functions the processes of
//! `finstack run` call.

use crate::cycle::{FinControl, TrajectoryRow};
use crate::fin_model::FinPlant;
use crate::live::{AppliedChange, ParamChange};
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
    /// Cycles a ramping live change takes (`finstack_model::live`).
    pub ramp_cycles: u64,
    /// Live-parameter changes `(k, change)`, applied at cycle k (`[[schedule]]`).
    pub schedule: Vec<(u64, ParamChange)>,
}

/// Simulates cycles k = 0..=`last_k` and returns one row per cycle. `progress` is called with
/// (k, last_k) every cycle.
pub fn simulate(setup: &SimSetup, progress: impl FnMut(u64, u64)) -> Vec<TrajectoryRow> {
    simulate_logged(setup, progress, |_| {})
}

/// [`simulate`], reporting every live-parameter change of the schedule to `changed` as it is
/// applied.
pub fn simulate_logged(
    setup: &SimSetup,
    mut progress: impl FnMut(u64, u64),
    mut changed: impl FnMut(AppliedChange),
) -> Vec<TrajectoryRow> {
    let SimSetup { period_s, last_k, .. } = *setup;
    let mut ctl = FinControl::new(&setup.gains, setup.reference.clone(), period_s, setup.ramp_cycles)
        .with_schedule(setup.schedule.clone());
    let mut plant = FinPlant::new(&setup.plant, period_s);
    let mut y = plant.output();
    let mut rows = Vec::with_capacity(last_k as usize + 1);
    for k in 0..=last_k {
        ctl.begin_cycle(k, &mut changed);
        let row = ctl.track(k, y.y_mm);
        rows.push(row);
        let applied = ValveChannels::from_command(row.u_v, setup.valve_max_v);
        y = plant.advance(applied.u_eff_v());
        progress(k, last_k);
    }
    rows
}
