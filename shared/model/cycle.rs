//! The body of one control cycle, shared by `finstack sim` and the real-time controller:
//! reference at t_k, one ADRC step on the measurement, and the trajectory row that records
//! it. Keeping it in one place is what makes `sim` and `run` agree bit for bit.

use crate::adrc::Adrc;
use crate::fin_model::sample_time_s;
use crate::reference::Reference;

/// Runs cycle `k` on measurement `y_mm`; returns the row (whose `u_v` is the command).
pub fn control_cycle(ctl: &mut Adrc, reference: &Reference, k: u64, period_s: f64, y_mm: f64) -> TrajectoryRow {
    let z_d_mm = reference.at_sample(k, period_s);
    let step = ctl.step(y_mm, z_d_mm);
    TrajectoryRow {
        k,
        t_s: sample_time_s(k, period_s),
        z_d_mm,
        y_mm,
        z1_hat_mm: step.z1_hat_mm,
        z2_hat: step.z2_hat,
        u_v: step.u_v,
        r_mm: step.r_mm,
    }
}

/// Row k of a trajectory: the measurement y_k (CSV column `z_mm`, as in DESIGN.md §6), the estimates ẑ1_k, ẑ2_k used in cycle k (before the
/// observer update), the command u_k and the error r_k.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrajectoryRow {
    /// Cycle index from 0.
    pub k: u64,
    /// t_k = k·period_s.
    pub t_s: f64,
    /// Reference z_d(t_k), mm.
    pub z_d_mm: f64,
    /// Measured position y_k, mm.
    pub y_mm: f64,
    /// ẑ1_k, mm.
    pub z1_hat_mm: f64,
    /// ẑ2_k, mm/s.
    pub z2_hat: f64,
    /// u_k, V.
    pub u_v: f64,
    /// r_k = z_d − y, mm.
    pub r_mm: f64,
}
