//! The body of one control cycle, shared by `finstack sim`, the real-time controller and
//! `finstack replay`: reference at t_k, one ADRC step on the measurement, and the trajectory
//! row that records it; and [`FinControl`], one fin's control state around it (its mode and
//! its live parameters). Keeping it in one place is what makes `sim` and `run` agree bit for
//! bit, and what lets `replay` recompute every recorded command.

use crate::adrc::Adrc;
use crate::fin_model::sample_time_s;
use crate::live::{self, AppliedChange, ChangeOrigin, LiveError, LiveParam, ParamChange, Ramp, Ramps};
use crate::params::AdrcGains;
use crate::reference::Reference;

/// Runs cycle `k` on measurement `y_mm`; returns the row (whose `u_v` is the command).
pub fn control_cycle(ctl: &mut Adrc, reference: &Reference, k: u64, period_s: f64, y_mm: f64) -> TrajectoryRow {
    control_cycle_applying(ctl, reference, k, period_s, y_mm, None)
}

/// [`control_cycle`], the observer fed `applied_v` when given ([`Adrc::step_applying`]).
pub fn control_cycle_applying(
    ctl: &mut Adrc,
    reference: &Reference,
    k: u64,
    period_s: f64,
    y_mm: f64,
    applied_v: Option<f64>,
) -> TrajectoryRow {
    let z_d_mm = reference.at_sample(k, period_s);
    let step = ctl.step_applying(y_mm, z_d_mm, applied_v);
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

/// What the controller does with the next fresh state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Normal ADRC steps.
    Tracking,
    /// No fresh state (the source is gone or silent): u = 0, observer frozen. On the next
    /// fresh state ẑ1 is re-seeded to y (ẑ2 kept), so control resumes without a kick.
    Holding,
    /// A new source was switched to, or the run resumed after a controller restart: the next
    /// fresh state re-seeds ẑ1 to y. Unlike `Holding`, a lockstep cycle still waits for it.
    Reseed,
}

/// One fin's control state: the ADRC, its reference, its [`Mode`] and its live parameters
/// (the values in use, the ramps in flight, the config's schedule). `finstack sim`, the
/// real-time controller and `finstack replay` drive one of these per fin through the same
/// calls — [`FinControl::apply`] for an operator's change, then for each cycle run
/// [`FinControl::begin_cycle`] and [`FinControl::track`] or [`FinControl::hold`] — so they
/// compute the same commands. Nothing here allocates after [`FinControl::new`].
#[derive(Debug, Clone, PartialEq)]
pub struct FinControl {
    ctl: Adrc,
    gains: AdrcGains,
    reference: Reference,
    period_s: f64,
    mode: Mode,
    ramp_cycles: u64,
    ramps: Ramps,
    /// `(k, change)` sorted by k; those before `next_scheduled` are applied.
    schedule: Vec<(u64, ParamChange)>,
    next_scheduled: usize,
}

impl FinControl {
    /// A controller at rest for `reference`, with period `period_s`; a ramping live change
    /// takes `ramp_cycles` cycles (1: at once).
    pub fn new(gains: &AdrcGains, reference: Reference, period_s: f64, ramp_cycles: u64) -> Self {
        Self {
            ctl: Adrc::new(gains, period_s),
            gains: *gains,
            reference,
            period_s,
            mode: Mode::Tracking,
            ramp_cycles: ramp_cycles.max(1),
            ramps: [None; live::LIVE_PARAMS],
            schedule: Vec::new(),
            next_scheduled: 0,
        }
    }

    /// The same, with the changes of a `[[schedule]]`: each `(k, change)` is applied at the
    /// first cycle run with index ≥ k (those of one k together, in the order given).
    pub fn with_schedule(mut self, mut schedule: Vec<(u64, ParamChange)>) -> Self {
        schedule.sort_by_key(|(k, _)| *k);
        self.schedule = schedule;
        self
    }

    /// The mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Sets the mode (a switch of source or a resumed run: [`Mode::Reseed`]).
    pub fn set_mode(&mut self, mode: Mode) {
        self.mode = mode;
    }

    /// The ADRC.
    pub fn adrc(&self) -> &Adrc {
        &self.ctl
    }

    /// The reference in use.
    pub fn reference(&self) -> &Reference {
        &self.reference
    }

    /// The gains in use.
    pub fn gains(&self) -> &AdrcGains {
        &self.gains
    }

    /// How many cycles a ramping change takes.
    pub fn ramp_cycles(&self) -> u64 {
        self.ramp_cycles
    }

    /// The value of `param` in use (NaN: a reference parameter of a reference that is not a
    /// sine).
    pub fn value(&self, param: LiveParam) -> f64 {
        live::read(param, &self.gains, &self.reference)
    }

    /// Checks `changes` without applying them: the first that breaks its rule.
    pub fn check(&self, changes: &[ParamChange]) -> Result<(), LiveError> {
        for c in changes {
            c.param.check(c.value).map_err(|rule| LiveError::Rule { param: c.param, value: c.value, rule })?;
            if c.param.is_reference() && !matches!(self.reference, Reference::Sine { .. }) {
                return Err(LiveError::NotASine { param: c.param });
            }
        }
        Ok(())
    }

    /// Applies `changes` at cycle `k`, all or none: every one is checked first. Each applied
    /// change is reported to `applied`. A ramping one takes effect from this cycle's
    /// [`FinControl::begin_cycle`] on; the others at once.
    pub fn apply(
        &mut self,
        k: u64,
        changes: &[ParamChange],
        mut applied: impl FnMut(AppliedChange),
    ) -> Result<(), LiveError> {
        self.check(changes)?;
        for c in changes {
            let ramp = if c.param.ramps() { self.ramp_cycles } else { 1 };
            applied(self.apply_one(k, *c, ramp, ChangeOrigin::Operator));
        }
        self.ctl.retune(&self.gains);
        Ok(())
    }

    /// A change as a recording lists it (`finstack replay`): applied at cycle `k` over the
    /// recorded `ramp_cycles`, unchecked (it was applied once already).
    pub fn apply_recorded(&mut self, k: u64, c: ParamChange, ramp_cycles: u64, origin: ChangeOrigin) {
        self.apply_one(k, c, ramp_cycles.max(1), origin);
        self.ctl.retune(&self.gains);
    }

    /// A restarted controller taking over a run at cycle `k`: the schedule's changes due
    /// before k, then `values` (what its predecessor last ran with), all at once, each
    /// reported to `applied`. Ramps its predecessor had in flight end at their targets.
    pub fn resume(&mut self, k: u64, values: &[ParamChange], mut applied: impl FnMut(AppliedChange)) {
        while let Some(&(due, c)) = self.schedule.get(self.next_scheduled) {
            if due >= k {
                break;
            }
            self.next_scheduled += 1;
            if self.check(&[c]).is_ok() {
                applied(self.apply_one(k, c, 1, ChangeOrigin::Resumed));
            }
        }
        for c in values {
            if self.check(&[*c]).is_ok() && self.value(c.param).to_bits() != c.value.to_bits() {
                applied(self.apply_one(k, *c, 1, ChangeOrigin::Resumed));
            }
        }
        self.ctl.retune(&self.gains);
    }

    fn apply_one(&mut self, k: u64, c: ParamChange, ramp_cycles: u64, origin: ChangeOrigin) -> AppliedChange {
        let from = self.value(c.param);
        if ramp_cycles > 1 {
            self.ramps[live::slot(c.param)] = Some(Ramp { k0: k, from, to: c.value, cycles: ramp_cycles });
        } else {
            self.ramps[live::slot(c.param)] = None;
            live::write(c.param, c.value, sample_time_s(k, self.period_s), &mut self.gains, &mut self.reference);
        }
        AppliedChange { k, param: c.param, from, to: c.value, ramp_cycles, origin }
    }

    /// Starts cycle `k`: applies the scheduled changes that are due (each reported to
    /// `applied`; one that breaks a rule was refused when the config was loaded, and is
    /// skipped here) and moves every ramp to its value at k.
    pub fn begin_cycle(&mut self, k: u64, mut applied: impl FnMut(AppliedChange)) {
        let mut retune = false;
        while let Some(&(due, c)) = self.schedule.get(self.next_scheduled) {
            if due > k {
                break;
            }
            self.next_scheduled += 1;
            if self.check(&[c]).is_ok() {
                let ramp = if c.param.ramps() { self.ramp_cycles } else { 1 };
                applied(self.apply_one(k, c, ramp, ChangeOrigin::Schedule));
                retune = true;
            }
        }
        let t_s = sample_time_s(k, self.period_s);
        for (i, slot) in self.ramps.iter_mut().enumerate() {
            if let Some(ramp) = slot {
                let (value, over) = ramp.at(k);
                live::write(LiveParam::ALL[i], value, t_s, &mut self.gains, &mut self.reference);
                retune = true;
                if over {
                    *slot = None;
                }
            }
        }
        if retune {
            self.ctl.retune(&self.gains);
        }
    }

    /// Cycle `k` on a fresh measurement `y_mm`: one ADRC step. After a hold, a switch or a
    /// resume, ẑ1 is first re-seeded to y (ẑ2 kept), so control resumes without a kick.
    pub fn track(&mut self, k: u64, y_mm: f64) -> TrajectoryRow {
        self.track_applying(k, y_mm, None)
    }

    /// [`FinControl::track`], with the observer fed `applied_v` (what went into the plant)
    /// instead of its own command when given: `finstack replay --set`, open loop.
    pub fn track_applying(&mut self, k: u64, y_mm: f64, applied_v: Option<f64>) -> TrajectoryRow {
        if self.mode != Mode::Tracking {
            let z2 = self.ctl.eso().z2_hat();
            self.ctl.eso_mut().set_estimates(y_mm, z2);
            self.mode = Mode::Tracking;
        }
        control_cycle_applying(&mut self.ctl, &self.reference, k, self.period_s, y_mm, applied_v)
    }

    /// Cycle `k` with no fresh state: u = 0, the observer frozen; `y_mm` is the newest
    /// measurement there is (NaN: none).
    pub fn hold(&mut self, k: u64, y_mm: f64) -> TrajectoryRow {
        self.mode = Mode::Holding;
        let z_d_mm = self.reference.at_sample(k, self.period_s);
        TrajectoryRow {
            k,
            t_s: sample_time_s(k, self.period_s),
            z_d_mm,
            y_mm,
            z1_hat_mm: self.ctl.eso().z1_hat_mm(),
            z2_hat: self.ctl.eso().z2_hat(),
            u_v: 0.0,
            r_mm: z_d_mm - y_mm,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn control() -> FinControl {
        FinControl::new(&AdrcGains::default(), Reference::sine(70.0, 0.2, 0.0, 0.0), 0.01, 10)
    }

    #[test]
    fn a_refused_request_changes_nothing() {
        let mut fc = control();
        let before = fc.clone();
        let bad =
            [ParamChange { param: LiveParam::K, value: 60.0 }, ParamChange { param: LiveParam::Alpha, value: 1.5 }];
        let mut reported = 0;
        let e = fc.apply(5, &bad, |_| reported += 1).unwrap_err();
        assert_eq!(e.param(), LiveParam::Alpha);
        assert_eq!(reported, 0);
        assert_eq!(fc, before);
        let mut steps = FinControl::new(&AdrcGains::default(), Reference::Steps(vec![(0.0, 1.0)]), 0.01, 10);
        let e = steps.apply(5, &[ParamChange { param: LiveParam::OffsetMm, value: 3.0 }], |_| {}).unwrap_err();
        assert_eq!(e, LiveError::NotASine { param: LiveParam::OffsetMm });
    }

    #[test]
    fn a_gain_change_ramps_the_command_and_keeps_the_observer() {
        // Two controllers fed the same measurements; one gets k 50 → 100 at cycle 20.
        let (mut a, mut b) = (control(), control());
        let y = |k: u64| 10.0 * (k as f64 * 0.05).sin();
        for k in 0..20 {
            a.begin_cycle(k, |_| {});
            b.begin_cycle(k, |_| {});
            assert_eq!(a.track(k, y(k)), b.track(k, y(k)));
        }
        let z_before = (b.adrc().eso().z1_hat_mm(), b.adrc().eso().z2_hat());
        b.apply(20, &[ParamChange { param: LiveParam::K, value: 100.0 }], |c| {
            assert_eq!((c.k, c.from, c.to, c.ramp_cycles, c.origin), (20, 50.0, 100.0, 10, ChangeOrigin::Operator));
        })
        .unwrap();
        assert_eq!((b.adrc().eso().z1_hat_mm(), b.adrc().eso().z2_hat()), z_before, "the observer is kept");
        // The new gain's full effect on cycle 20 (what an unramped change would command).
        let mut jump = a.clone();
        jump.gains.k = 100.0;
        jump.ctl.retune(&jump.gains);
        let full = jump.track(20, y(20)).u_v;
        a.begin_cycle(20, |_| {});
        b.begin_cycle(20, |_| {});
        let (old, ramped) = (a.track(20, y(20)).u_v, b.track(20, y(20)).u_v);
        assert!(full != old, "the change moves the command");
        let expected = old + (full - old) / 10.0;
        assert!((ramped - expected).abs() <= 1e-12 * expected.abs().max(1.0), "{ramped} vs {expected}");
        for k in 21..40 {
            b.begin_cycle(k, |_| {});
            b.track(k, y(k));
        }
        assert_eq!(b.value(LiveParam::K), 100.0);
    }

    #[test]
    fn a_schedule_is_the_same_as_an_operator_change_at_the_same_cycle() {
        let change = ParamChange { param: LiveParam::B0, value: 6000.0 };
        let mut scheduled = control().with_schedule(vec![(30, change)]);
        let mut live = control();
        let mut seen = Vec::new();
        for k in 0..60 {
            if k == 30 {
                live.apply(k, &[change], |_| {}).unwrap();
            }
            scheduled.begin_cycle(k, |c| seen.push(c));
            live.begin_cycle(k, |_| {});
            let y = k as f64 * 0.7;
            assert_eq!(scheduled.track(k, y), live.track(k, y), "cycle {k}");
        }
        assert_eq!(seen.len(), 1);
        assert!(seen[0].origin == ChangeOrigin::Schedule && seen[0].k == 30 && seen[0].from == 8000.0);
    }

    #[test]
    fn a_resumed_controller_takes_the_past_schedule_and_its_predecessors_values_at_once() {
        let k80 = ParamChange { param: LiveParam::K, value: 80.0 };
        let b0 = ParamChange { param: LiveParam::B0, value: 7000.0 };
        let later = ParamChange { param: LiveParam::Xi1, value: 20.0 };
        let mut fc = control().with_schedule(vec![(100, k80), (500, later)]);
        let mut seen = Vec::new();
        // The predecessor had k from the schedule, then an operator's k = 60 and b0.
        fc.resume(300, &[ParamChange { param: LiveParam::K, value: 60.0 }, b0], |c| seen.push(c));
        assert_eq!(fc.value(LiveParam::K), 60.0);
        assert_eq!(fc.value(LiveParam::B0), 7000.0);
        assert!(seen.iter().all(|c| c.origin == ChangeOrigin::Resumed && c.ramp_cycles == 1 && c.k == 300));
        assert_eq!(seen.len(), 3, "{seen:?}");
        // The schedule's later entry still comes at its cycle.
        fc.begin_cycle(499, |_| panic!("nothing is due yet"));
        let mut due = Vec::new();
        fc.begin_cycle(500, |c| due.push(c.param));
        assert_eq!(due, [LiveParam::Xi1]);
    }

    #[test]
    fn a_hold_then_a_fresh_state_reseeds_without_a_kick() {
        let mut fc = control();
        for k in 0..10 {
            fc.track(k, 1.0 + k as f64);
        }
        let z2 = fc.adrc().eso().z2_hat();
        let row = fc.hold(10, f64::NAN);
        assert_eq!((row.u_v, fc.mode()), (0.0, Mode::Holding));
        let row = fc.track(11, 42.0);
        assert_eq!((row.z1_hat_mm, row.z2_hat, fc.mode()), (42.0, z2, Mode::Tracking));
    }
}
