//! The rules of DESIGN.md §6: [`Config::validate`] collects every broken one.

use finstack_model::live::LiveParam;

use crate::validator::Validator;
use crate::{hardware, live, reference_file};
use crate::{Config, ConfigError, ReferenceConfig, MAX_DURATION_S, MAX_FINS, MAX_PREFIX_LEN, MIN_PERIOD_S};

impl Config {
    /// Checks every rule of DESIGN.md §6 and returns all broken ones.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut v = Validator::default();
        self.check_into(&mut v);
        v.into_result()
    }

    pub(crate) fn check_into(&self, v: &mut Validator) {
        if self.name.is_empty() || self.name.contains(['/', '\\']) || self.name == "." || self.name == ".." {
            v.push("name", &format!("{:?}", self.name), "must be a non-empty file name without '/'");
        }
        let l = &self.loop_;
        if v.positive("loop.period_s", l.period_s) && l.period_s < MIN_PERIOD_S {
            v.push(
                "loop.period_s",
                &l.period_s.to_string(),
                &format!("must be at least {MIN_PERIOD_S} s (10 kHz; the valve driver's shortest wait)"),
            );
        }
        if v.finite("loop.duration_s", l.duration_s) && l.period_s.is_finite() && l.duration_s < l.period_s {
            v.push("loop.duration_s", &l.duration_s.to_string(), "must satisfy duration_s >= period_s");
        } else if l.duration_s > MAX_DURATION_S {
            v.push(
                "loop.duration_s",
                &l.duration_s.to_string(),
                &format!("must be at most {MAX_DURATION_S} s (one day)"),
            );
        }
        if let Some(d) = l.deadline_s {
            if v.finite("loop.deadline_s", d) && !(d > 0.0 && d <= l.period_s) {
                v.push("loop.deadline_s", &d.to_string(), "must satisfy 0 < deadline_s <= period_s");
            }
        }
        match &self.reference {
            ReferenceConfig::Sine { amplitude_mm, frequency_hz, phase_rad, offset_mm } => {
                v.finite("reference.amplitude_mm", *amplitude_mm);
                v.finite("reference.frequency_hz", *frequency_hz);
                v.finite("reference.phase_rad", *phase_rad);
                v.finite("reference.offset_mm", *offset_mm);
            }
            ReferenceConfig::Steps { steps } => check_steps(v, steps),
            ReferenceConfig::Chirp { amplitude_mm, f0_hz, f1_hz, offset_mm, sweep_s } => {
                check_chirp(v, [*amplitude_mm, *f0_hz, *f1_hz, *offset_mm], *sweep_s, l.period_s)
            }
            // checked below, with the fins
            ReferenceConfig::File { .. } => {}
        }
        let c = &self.controller;
        // The live parameters' rules are the model's, so `finstack set`, `[[schedule]]` and the
        // controller keep the same ones.
        for (param, value) in [
            (LiveParam::Xi1, c.xi1),
            (LiveParam::Xi2, c.xi2),
            (LiveParam::K, c.k),
            (LiveParam::B0, c.b0),
            (LiveParam::Delta, c.delta),
            (LiveParam::UMaxV, c.u_max_v),
            (LiveParam::Alpha, c.alpha),
        ] {
            if let Err(rule) = param.check(value) {
                v.push(param.key(), &value.to_string(), rule);
            }
        }
        v.non_negative("controller.ramp_s", c.ramp_s);
        live::check(v, &self.schedule, self.loop_.duration_s, &self.fin_ids(), &self.reference);
        v.positive("controller.max_abs_y_mm", c.max_abs_y_mm);
        if c.stale_after_periods == 0 {
            v.push("controller.stale_after_periods", "0", "must be at least 1");
        }
        for name in &c.control_nodes {
            if name.is_empty() || name.len() > 128 || !name.chars().all(|ch| ch.is_ascii_graphic()) {
                v.push(
                    "controller.control_nodes",
                    name,
                    "each must be an iceoryx2 node name: 1 to 128 printable ASCII characters, no spaces",
                );
            }
        }
        for name in &c.state_nodes {
            let stack_role = ["fin-controller", "fin-valve", "fin-logger", "fin-sentinel", "fin-bridge"]
                .iter()
                .any(|role| name.starts_with(role));
            if name.is_empty() || name.len() > 128 || !name.chars().all(|ch| ch.is_ascii_graphic()) {
                v.push(
                    "controller.state_nodes",
                    name,
                    "each must be an iceoryx2 node name: 1 to 128 printable ASCII characters, no spaces",
                );
            } else if stack_role {
                v.push("controller.state_nodes", name, "must not name a stack process that sends no states (fin-controller, fin-valve, fin-logger, fin-sentinel, fin-bridge)");
            }
        }
        let p = &self.plant;
        v.positive("plant.L_mm", p.l_mm);
        if v.finite("plant.s_mm", p.s_mm) && p.l_mm.is_finite() && !(p.s_mm >= 0.0 && p.s_mm <= 3.0 * p.l_mm) {
            v.push("plant.s_mm", &p.s_mm.to_string(), "must satisfy 0 <= s_mm <= 3·L_mm");
        }
        v.non_negative("plant.actuator_lag_s", p.actuator_lag_s);
        v.non_negative("plant.delay_s", p.delay_s);
        v.non_negative("plant.noise_std_mm", p.noise_std_mm);
        v.positive("plant.rate_hz", p.rate_hz);
        for (name, spec) in [
            ("plant.f_mm", &p.f_mm),
            ("plant.f_theta_deg", &p.f_theta_deg),
            ("plant.f_psi_deg", &p.f_psi_deg),
            ("plant.f_s1_mm", &p.f_s1_mm),
            ("plant.f_s2_mm", &p.f_s2_mm),
        ] {
            v.finite(&format!("{name}.offset"), spec.offset);
            v.finite(&format!("{name}.amplitude"), spec.amplitude);
            v.finite(&format!("{name}.omega_rad_s"), spec.omega_rad_s);
            v.finite(&format!("{name}.phase_rad"), spec.phase_rad);
        }
        v.positive("valve.max_v", self.valve.max_v);
        if self.valve.watchdog_periods == 0 {
            v.push("valve.watchdog_periods", "0", "must be at least 1");
        }
        let prefix = &self.ipc.prefix;
        if prefix.is_empty()
            || !prefix.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-' || ch == '.')
        {
            v.push("ipc.prefix", &format!("{prefix:?}"), "must be non-empty ASCII letters, digits, '_', '-' or '.'");
        } else if prefix.len() > MAX_PREFIX_LEN {
            v.push(
                "ipc.prefix",
                &format!("{prefix:?}"),
                &format!("must be at most {MAX_PREFIX_LEN} characters (it is {})", prefix.len()),
            );
        } else if prefix.starts_with('.') {
            v.push("ipc.prefix", &format!("{prefix:?}"), "must not start with '.' (no '.', '..' or hidden files)");
        }
        let rt = &self.rt;
        for (name, prio) in [
            ("rt.controller_priority", rt.controller_priority),
            ("rt.valve_priority", rt.valve_priority),
            ("rt.plant_priority", rt.plant_priority),
        ] {
            if !(1..=99).contains(&prio) {
                v.push(name, &prio.to_string(), "must be a SCHED_FIFO priority in 1..=99");
            }
        }
        if rt.valve_priority >= rt.controller_priority {
            v.push("rt.valve_priority", &rt.valve_priority.to_string(), "must be below rt.controller_priority");
        }
        let r = &self.recording;
        if !(0..=19).contains(&r.zstd_level) {
            v.push("recording.zstd_level", &r.zstd_level.to_string(), "must be in 0..=19 (0: uncompressed chunks)");
        }
        for (name, value) in [("recording.segment_mb", r.segment_mb), ("recording.segment_s", r.segment_s)] {
            if !(value.is_finite() && value >= 0.0) {
                v.push(name, &value.to_string(), "must be 0 (no limit) or a positive number");
            }
        }
        if r.segment_mb > 0.0 && r.segment_mb < 1.0 {
            v.push("recording.segment_mb", &r.segment_mb.to_string(), "must be at least 1 MB (or 0: no size limit)");
        }
        if r.segment_s > 0.0 && r.segment_s < 1.0 {
            v.push("recording.segment_s", &r.segment_s.to_string(), "must be at least 1 s (or 0: no time limit)");
        }
        let s = &self.sentinel;
        if v.positive("sentinel.rate_hz", s.rate_hz) && s.rate_hz > 1.0 / MIN_PERIOD_S {
            v.push("sentinel.rate_hz", &s.rate_hz.to_string(), "must be at most 10000 Hz");
        }
        v.positive("sentinel.threshold_us", s.threshold_us);
        if !(1..=99).contains(&s.priority) {
            v.push("sentinel.priority", &s.priority.to_string(), "must be a SCHED_FIFO priority in 1..=99");
        } else if s.enabled && s.priority <= rt.controller_priority.max(rt.valve_priority).max(rt.plant_priority) {
            v.push(
                "sentinel.priority",
                &s.priority.to_string(),
                "must be above every stack process's priority (rt.controller_priority and the others)",
            );
        }
        if !(1..=99).contains(&rt.hardware_priority) {
            v.push(
                "rt.hardware_priority",
                &rt.hardware_priority.to_string(),
                "must be a SCHED_FIFO priority in 1..=99",
            );
        } else if rt.hardware_priority >= rt.valve_priority {
            v.push("rt.hardware_priority", &rt.hardware_priority.to_string(), "must be below rt.valve_priority");
        }
        let f = &self.fins;
        let fins_ok = if !(1..=MAX_FINS).contains(&f.count) {
            v.push("fins.count", &f.count.to_string(), &format!("must be in 1..={MAX_FINS}"));
            false
        } else if self.fin.id.checked_add(f.count).is_none() {
            v.push("fins.count", &f.count.to_string(), "must keep fin.id + fins.count - 1 a valid fin id");
            false
        } else {
            true
        };
        // The per-fin map is checked for the fins of this config (`--fins N` applied).
        hardware::check(v, &self.hardware, if fins_ok { self.fin_ids() } else { Vec::new() });
        hardware::check_omron_fins(v, &self.hardware, self.valve.max_v, if fins_ok { f.count } else { 1 });
        v.finite("fins.phase_step_rad", f.phase_step_rad);
        if let ReferenceConfig::File { path, repeat, table, .. } = &self.reference {
            let fins = if fins_ok { self.fin_ids() } else { Vec::new() };
            let limits = reference_file::Limits { max_abs_y_mm: c.max_abs_y_mm, repeat: *repeat, fins: &fins };
            match table {
                Some(table) => reference_file::check(v, path, table, &limits),
                // reading it failed, and said why
                None if v.errors.iter().any(|e| e.field.starts_with("reference.path")) => {}
                None => v.push(
                    "reference.path",
                    &format!("{:?}", path.display().to_string()),
                    "was not read: Config::load reads a reference file (Config::read_reference_file for a config from a string)",
                ),
            }
        }
    }
}

/// A chirp: finite amplitude and offset, both frequencies positive and at most a quarter of
/// the sampling rate (four samples a cycle at f1), and a positive sweep.
fn check_chirp(
    v: &mut Validator,
    [amplitude_mm, f0_hz, f1_hz, offset_mm]: [f64; 4],
    sweep_s: Option<f64>,
    period_s: f64,
) {
    v.finite("reference.amplitude_mm", amplitude_mm);
    v.finite("reference.offset_mm", offset_mm);
    let max_hz = 0.25 / period_s;
    for (field, f) in [("reference.f0_hz", f0_hz), ("reference.f1_hz", f1_hz)] {
        if v.finite(field, f) && !(f > 0.0 && f <= max_hz) {
            v.push(
                field,
                &f.to_string(),
                &format!(
                    "must satisfy 0 < {} <= 0.25 / loop.period_s = {max_hz} Hz (four samples a cycle)",
                    &field[10..]
                ),
            );
        }
    }
    if let Some(t) = sweep_s {
        v.positive("reference.sweep_s", t);
    }
}

fn check_steps(v: &mut Validator, steps: &[[f64; 2]]) {
    if steps.is_empty() {
        v.push("reference.steps", "[]", "must hold at least one [t_s, z_mm] step");
        return;
    }
    for (i, [t, z]) in steps.iter().enumerate() {
        v.finite(&format!("reference.steps[{i}][0]"), *t);
        v.finite(&format!("reference.steps[{i}][1]"), *z);
    }
    if steps[0][0] != 0.0 {
        v.push("reference.steps[0][0]", &steps[0][0].to_string(), "the first step must be at t = 0");
    }
    for i in 1..steps.len() {
        if steps[i][0].partial_cmp(&steps[i - 1][0]) != Some(std::cmp::Ordering::Greater) {
            v.push(
                &format!("reference.steps[{i}][0]"),
                &steps[i][0].to_string(),
                &format!("step times must be strictly increasing (previous is {})", steps[i - 1][0]),
            );
        }
    }
}
