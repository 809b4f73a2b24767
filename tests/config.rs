//! Config parsing and validation (DESIGN.md §6): every rule produces an error naming the
//! field, the value and the rule; every error is reported at once; defaults are documented.

use finstack::{Config, ConfigError};

fn errors_of(toml_text: &str) -> Vec<String> {
    let cfg = Config::from_toml_str(toml_text).expect("parses");
    match cfg.validate() {
        Ok(()) => Vec::new(),
        Err(ConfigError::Invalid(errs)) => errs.iter().map(ToString::to_string).collect(),
        Err(other) => panic!("unexpected {other}"),
    }
}

#[test]
fn the_embedded_default_is_valid_and_equals_default() {
    let embedded = Config::embedded_default();
    embedded.validate().unwrap();
    assert_eq!(embedded, Config::default(), "config/default.toml must document Config::default()");
}

#[test]
fn default_toml_documents_every_field_with_a_comment() {
    // Every `key = value` line of the default file carries a comment (unit and rule) on it or
    // just above it, and
    // every field of the serialised default appears in it.
    let text = finstack::config::DEFAULT_TOML;
    let mut previous = "";
    for line in text.lines() {
        let l = line.trim();
        if !(l.is_empty() || l.starts_with('#') || l.starts_with('[')) {
            let commented = l.contains('#') || previous.starts_with('#');
            assert!(commented, "undocumented line in default.toml: {l}");
        }
        previous = l;
    }
    let value: toml::Value = toml::from_str(&Config::default().to_toml_string()).unwrap();
    for (section, v) in value.as_table().unwrap() {
        match v.as_table() {
            Some(t) => {
                for (key, v) in t {
                    let documented = |k: &str| text.lines().any(|l| l.trim_start().starts_with(&format!("{k} ")));
                    match v.as_table() {
                        // A sub-table with a header of its own (`[hardware.omron_fins]`): the
                        // header and each of its keys; an inline table is one `key = {…}` line.
                        Some(sub) if !documented(key) => {
                            let header = format!("[{section}.{key}]");
                            assert!(text.contains(&header), "{header} is not in default.toml");
                            for k in sub.keys() {
                                assert!(documented(k), "{section}.{key}.{k} is not in default.toml");
                            }
                        }
                        _ => assert!(documented(key), "{section}.{key} is not in default.toml"),
                    }
                }
            }
            None => assert!(text.contains(&format!("{section} = "))),
        }
    }
}

#[test]
fn every_shipped_config_is_valid() {
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config");
    let mut names = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let path = e.path();
        if path.extension().is_some_and(|x| x == "toml") {
            Config::load(Some(&path)).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            names.push(path.file_stem().unwrap().to_string_lossy().into_owned());
        }
    }
    for name in ["paper-sine", "paper-step", "default", "identify"] {
        assert!(names.iter().any(|n| n == name), "config/{name}.toml is read: {names:?}");
    }
}

/// `config/identify.toml` is the identification experiment docs/identify.md names: the
/// paper's fin and gains on a chirp, the sweep as long as the run.
#[test]
fn the_identification_config_sweeps_over_the_whole_run() {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/identify.toml");
    let cfg = Config::load(Some(&path)).unwrap();
    let finstack::ReferenceConfig::Chirp { sweep_s, f0_hz, f1_hz, .. } = cfg.fin_reference(0) else {
        panic!("identify.toml is a chirp: {:?}", cfg.reference)
    };
    assert_eq!(sweep_s, Some(cfg.loop_.duration_s));
    assert!(f0_hz < f1_hz);
    let paper = Config::load(Some(&path.with_file_name("paper-sine.toml"))).unwrap();
    assert_eq!((cfg.plant.params(), cfg.controller.gains()), (paper.plant.params(), paper.controller.gains()));
}

#[test]
fn each_rule_names_field_value_and_rule() {
    let cases: &[(&str, &str)] = &[
        ("[loop]\nperiod_s = 0.0", "loop.period_s = 0: must satisfy period_s > 0"),
        ("[loop]\nperiod_s = -0.01", "loop.period_s = -0.01: must satisfy period_s > 0"),
        ("[loop]\nperiod_s = nan", "loop.period_s = NaN: must be a finite number"),
        ("[loop]\nduration_s = 0.001", "loop.duration_s = 0.001: must satisfy duration_s >= period_s"),
        ("[loop]\nduration_s = inf", "loop.duration_s = inf: must be a finite number"),
        ("[loop]\ndeadline_s = 0.02", "loop.deadline_s = 0.02: must satisfy 0 < deadline_s <= period_s"),
        ("[loop]\ndeadline_s = 0.0", "loop.deadline_s = 0: must satisfy 0 < deadline_s <= period_s"),
        ("[controller]\nxi1 = 0.0", "controller.xi1 = 0: must satisfy xi1 > 0"),
        ("[plant]\ndelay_s = -0.01", "plant.delay_s = -0.01: must satisfy delay_s >= 0"),
        (
            "[reference]\nkind = \"chirp\"\namplitude_mm = 40.0\nf0_hz = 0.0\nf1_hz = 2.0",
            "reference.f0_hz = 0: must satisfy 0 < f0_hz <= 0.25 / loop.period_s = 25 Hz (four samples a cycle)",
        ),
        (
            "[reference]\nkind = \"chirp\"\namplitude_mm = 40.0\nf0_hz = 0.1\nf1_hz = 30.0",
            "reference.f1_hz = 30: must satisfy 0 < f1_hz <= 0.25 / loop.period_s = 25 Hz (four samples a cycle)",
        ),
        (
            "[reference]\nkind = \"chirp\"\namplitude_mm = 40.0\nf0_hz = 0.1\nf1_hz = 2.0\nsweep_s = 0.0",
            "reference.sweep_s = 0: must satisfy sweep_s > 0",
        ),
        ("[controller]\nxi2 = -5.0", "controller.xi2 = -5: must satisfy xi2 > 0"),
        ("[controller]\nk = 0.0", "controller.k = 0: must satisfy k > 0"),
        ("[controller]\nb0 = -1.0", "controller.b0 = -1: must satisfy b0 > 0"),
        ("[controller]\ndelta = 0.0", "controller.delta = 0: must satisfy delta > 0"),
        ("[controller]\nu_max_v = 0.0", "controller.u_max_v = 0: must satisfy u_max_v > 0"),
        ("[controller]\nalpha = 1.5", "controller.alpha = 1.5: must satisfy 0 < alpha < 1"),
        ("[controller]\nalpha = 0.0", "controller.alpha = 0: must satisfy 0 < alpha < 1"),
        ("[controller]\nalpha = 1.0", "controller.alpha = 1: must satisfy 0 < alpha < 1"),
        ("[plant]\nL_mm = 0.0", "plant.L_mm = 0: must satisfy L_mm > 0"),
        ("[plant]\ns_mm = 106.0", "plant.s_mm = 106: must satisfy 0 <= s_mm <= 3·L_mm"),
        ("[plant]\ns_mm = -1.0", "plant.s_mm = -1: must satisfy 0 <= s_mm <= 3·L_mm"),
        ("[plant]\nactuator_lag_s = -0.1", "plant.actuator_lag_s = -0.1: must satisfy actuator_lag_s >= 0"),
        ("[plant]\nnoise_std_mm = -1.0", "plant.noise_std_mm = -1: must satisfy noise_std_mm >= 0"),
        ("[plant]\nf_theta_deg = { amplitude = nan }", "plant.f_theta_deg.amplitude = NaN: must be a finite number"),
        ("[reference]\nkind = \"steps\"\nsteps = []", "reference.steps = []: must hold at least one [t_s, z_mm] step"),
        (
            "[reference]\nkind = \"steps\"\nsteps = [[0.5, 1.0]]",
            "reference.steps[0][0] = 0.5: the first step must be at t = 0",
        ),
        (
            "[reference]\nkind = \"steps\"\nsteps = [[0.0, 1.0], [2.0, 3.0], [2.0, 4.0]]",
            "reference.steps[2][0] = 2: step times must be strictly increasing (previous is 2)",
        ),
        (
            "[reference]\nkind = \"sine\"\namplitude_mm = inf\nfrequency_hz = 1.0",
            "reference.amplitude_mm = inf: must be a finite number",
        ),
        ("[valve]\nmax_v = 0.0", "valve.max_v = 0: must satisfy max_v > 0"),
        ("[valve]\nwatchdog_periods = 0", "valve.watchdog_periods = 0: must be at least 1"),
        ("[rt]\ncontroller_priority = 100", "rt.controller_priority = 100: must be a SCHED_FIFO priority in 1..=99"),
        ("[ipc]\nprefix = \"a/b\"", "ipc.prefix = \"a/b\": must be non-empty ASCII letters, digits, '_', '-' or '.'"),
    ];
    for (text, expected) in cases {
        let errs = errors_of(text);
        assert!(errs.iter().any(|e| e == expected), "{text:?}: expected {expected:?}, got {errs:?}");
    }
}

#[test]
fn all_errors_are_collected_at_once() {
    let errs = errors_of("[controller]\nalpha = 2.0\nxi1 = -1.0\n[plant]\nL_mm = -3.0\n[valve]\nmax_v = 0.0\n");
    assert!(errs.len() >= 4, "{errs:?}");
}

#[test]
fn unknown_fields_and_bad_wave_are_rejected_by_name() {
    for (text, needle) in [
        ("[controller]\ngain = 1.0", "unknown field `gain`"),
        ("bogus = 1", "unknown field `bogus`"),
        ("[plant]\nf_mm = { amplitude = 1.0, wave = \"tan\" }", "unknown variant `tan`"),
        ("[reference]\nkind = \"ramp\"", "unknown variant `ramp`"),
        ("[controller]\ndiscretization = \"rk4\"", "unknown variant `rk4`"),
    ] {
        let err = Config::from_toml_str(text).unwrap_err().to_string();
        assert!(err.contains(needle), "{text:?}: {err}");
    }
}

#[test]
fn deadline_defaults_to_the_period() {
    let cfg = Config::from_toml_str("[loop]\nperiod_s = 0.002\nduration_s = 1.0").unwrap();
    assert_eq!(cfg.loop_.deadline_s(), 0.002);
    assert_eq!(cfg.loop_.cycles(), 501);
}

#[test]
fn periods_durations_and_prefixes_the_stack_cannot_serve_are_refused() {
    let e = errors_of("[loop]\nperiod_s = 0.00002\n");
    assert!(e.iter().any(|m| m.starts_with("loop.period_s = 0.00002: must be at least 0.0001 s")), "{e:?}");
    let e = errors_of("[loop]\nduration_s = 1000000.0\n");
    assert!(e.iter().any(|m| m.starts_with("loop.duration_s = 1000000: must be at most 86400 s")), "{e:?}");
    let long = "p".repeat(finstack::config::MAX_PREFIX_LEN + 1);
    let e = errors_of(&format!("[ipc]\nprefix = \"{long}\"\n"));
    assert!(e.iter().any(|m| m.starts_with("ipc.prefix") && m.contains("at most 32 characters")), "{e:?}");
    for dots in [".", "..", ".hidden"] {
        let e = errors_of(&format!("[ipc]\nprefix = \"{dots}\"\n"));
        assert!(
            e.iter().any(|m| m.starts_with("ipc.prefix") && m.contains("must not start with '.'")),
            "{dots}: {e:?}"
        );
    }
    // the fastest period allowed still validates
    assert!(errors_of(&format!("[loop]\nperiod_s = {}\nduration_s = 1.0\n", finstack::config::MIN_PERIOD_S)).is_empty());
}

fn finstack(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_finstack")).args(args).output().unwrap()
}

/// Exit 2 and one line on stderr containing every `needle`.
fn assert_usage_error(out: &std::process::Output, needles: &[&str]) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "{n:?} not in {stderr}");
    }
}

#[test]
fn command_line_inputs_are_checked_before_anything_starts() {
    let long = "x".repeat(200);
    let out = finstack(&["check", "--ipc-prefix", &long]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("ipc.prefix"));
    assert_usage_error(&finstack(&["run", "--ipc-prefix", ".."]), &["ipc.prefix", "\"..\""]);
    let duration = Config::default().loop_.duration_s;
    let beyond = format!("kill:plant@{}", duration + 1.0);
    assert_usage_error(&finstack(&["run", "--fault", &beyond]), &["--fault", "beyond the run", "loop.duration_s"]);
    assert_usage_error(
        &finstack(&["run", "--fault", "restart:plant@1"]),
        &["restart:plant@1", "without an earlier kill"],
    );
    assert_usage_error(&finstack(&["run", "--out", "/proc/finstack-run"]), &["--out /proc/finstack-run"]);
    assert_usage_error(&finstack(&["sim", "--out", "/proc/finstack-sim"]), &["--out /proc/finstack-sim"]);
    assert_usage_error(&finstack(&["bench", "--rate", "50000"]), &["--rate = 50000"]);
}
