//! Live parameters (issue 24): `[[schedule]]` and `finstack set` change the controller at a
//! cycle boundary, the change is recorded (`/fin/<id>/params`, `summary.json`), and a lockstep
//! run stays byte-equal to `finstack sim` with the same changes at the same cycles.

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use crate::common::*;
use finstack::config::Config;
use finstack::model::live::{first_cycle_at, LiveParam};

/// Two trajectories byte for byte; on a difference, the first row that differs.
fn assert_same_rows(got: &[u8], want: &[u8], what: &str) {
    if got != want {
        let (g, w) = (String::from_utf8_lossy(got), String::from_utf8_lossy(want));
        let first = g.lines().zip(w.lines()).position(|(a, b)| a != b);
        let row = |s: &str, i: Option<usize>| i.and_then(|i| s.lines().nth(i)).unwrap_or("(none)").to_string();
        panic!("{what}: first differing line {first:?}: {} vs {}", row(&g, first), row(&w, first));
    }
}

fn summary(dir: &Path) -> serde_json::Value {
    json(&dir.join("summary.json"))
}

/// The `live_changes` of a summary as (k, param key, to, origin).
fn changes(s: &serde_json::Value) -> Vec<(u64, String, f64, String)> {
    s["live_changes"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|c| {
                    (
                        c["k"].as_u64().unwrap(),
                        c["param"].as_str().unwrap().to_string(),
                        c["to"].as_f64().unwrap(),
                        c["origin"].as_str().unwrap().to_string(),
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

/// The `/fin/0/params` messages of a run as (k, param code, to, origin code).
fn recorded_params(out: &Path) -> Vec<(u64, u64, f64, u64)> {
    topic(&mcap_messages(&out.join("recording.mcap")), "params")
        .iter()
        .map(|m| {
            (
                m["k"].as_u64().unwrap(),
                m["param"].as_u64().unwrap(),
                m["to"].as_f64().unwrap(),
                m["origin"].as_u64().unwrap(),
            )
        })
        .collect()
}

const SCHEDULE: &str = "[loop]\nduration_s = 5.0\n\
    [[schedule]]\nt_s = 1.5\ncontroller.k = 80.0\ncontroller.b0 = 6000.0\n\
    [[schedule]]\nt_s = 3.0\nreference.amplitude_mm = 40.0\nreference.frequency_hz = 0.5\ncontroller.xi1 = 20.0\n";

#[test]
fn a_schedule_changes_the_run_exactly_where_it_says_and_run_equals_sim() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "scheduled", SCHEDULE);
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let plain = write_cfg(dir.path(), "plain", "[loop]\nduration_s = 5.0\n");

    let sim = sim_trajectory(&cfg_path, dir.path());
    let unscheduled = sim_trajectory(&plain, &dir.path().join("p"));
    assert_ne!(sim, unscheduled, "the schedule changes the trajectory");
    // Up to the first scheduled cycle the two are the same (the change is not early) ...
    let first_k = first_cycle_at(cfg.schedule[0].t_s, cfg.loop_.period_s) as usize;
    let lines = |b: &[u8]| String::from_utf8(b.to_vec()).unwrap().lines().map(str::to_string).collect::<Vec<_>>();
    let (a, b) = (lines(&sim), lines(&unscheduled));
    assert_eq!(a[..=first_k], b[..=first_k], "identical through cycle {} (header included)", first_k - 1);
    assert_ne!(a[first_k + 1], b[first_k + 1], "cycle {first_k} runs with the new gains");

    let out = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg_path, &out, &prefix("sch")));
    assert_same_rows(
        &std::fs::read(out.join("trajectory.csv")).unwrap(),
        &sim,
        "lockstep run == sim with the schedule",
    );

    // Every scheduled assignment is listed, at the cycle its t_s maps to.
    let mut expected: Vec<(u64, String, f64, String)> = cfg
        .schedule
        .iter()
        .flat_map(|e| {
            let k = first_cycle_at(e.t_s, cfg.loop_.period_s);
            e.changes().into_iter().map(move |c| (k, c.param.key().to_string(), c.value, "schedule".to_string()))
        })
        .collect();
    expected.sort_by(|x, y| (x.0, &x.1).cmp(&(y.0, &y.1)));
    for s in [summary(&out), summary(&dir.path().join("sim"))] {
        let mut got = changes(&s);
        got.sort_by(|x, y| (x.0, &x.1).cmp(&(y.0, &y.1)));
        assert_eq!(got, expected);
    }
    let mut rec: Vec<(u64, String, f64, String)> = recorded_params(&out)
        .into_iter()
        .map(|(k, code, to, origin)| {
            let key = LiveParam::from_code(code as u32).unwrap().key().to_string();
            (k, key, to, if origin == 1 { "schedule".into() } else { "operator".into() })
        })
        .collect();
    rec.sort_by(|x, y| (x.0, &x.1).cmp(&(y.0, &y.1)));
    assert_eq!(rec, expected, "the recording's /fin/0/params");
}

/// The cycle `finstack set` printed: `... (from cycle k = N)`.
fn set_cycle(stdout: &str) -> u64 {
    let tail = stdout.rsplit("k = ").next().unwrap();
    tail.trim().trim_end_matches(')').parse().unwrap_or_else(|_| panic!("no cycle in {stdout:?}"))
}

#[test]
fn finstack_set_changes_a_running_stack_at_the_cycle_it_names_as_a_schedule_would() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "settable", "[loop]\nduration_s = 6.0\n");
    let out = dir.path().join("run");
    let pfx = prefix("set");
    let mut stack = Guard(run_cmd(&cfg_path, &out, &pfx).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));
    let set = finstack(&["set", "--ipc-prefix", &pfx, "--timeout-ms", "10000", "--config"])
        .arg(&cfg_path)
        .args(["controller.k=65", "controller.b0=7000", "reference.offset_mm=5"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&set.stdout).to_string();
    assert!(set.status.success(), "set: {stdout}{}", String::from_utf8_lossy(&set.stderr));
    let k = set_cycle(&stdout);
    let status = wait_exit(&mut stack.0, Duration::from_secs(60));
    assert!(status.success());

    let got = changes(&summary(&out));
    let mut keys: Vec<&str> = got.iter().map(|c| c.1.as_str()).collect();
    keys.sort();
    assert_eq!(keys, ["controller.b0", "controller.k", "reference.offset_mm"]);
    assert!(got.iter().all(|c| c.0 == k && c.3 == "operator"), "{got:?} at k = {k}");
    assert_eq!(recorded_params(&out).iter().filter(|p| p.0 == k && p.3 == 2).count(), 3);

    // The same change as a schedule at t_k = k·period, simulated: byte-equal to the run.
    let period = Config::load(Some(&cfg_path)).unwrap().loop_.period_s;
    let t_s = k as f64 * period;
    let equivalent = write_cfg(
        dir.path(),
        "equivalent",
        &format!(
            "[loop]\nduration_s = 6.0\n[[schedule]]\nt_s = {t_s}\ncontroller.k = 65.0\ncontroller.b0 = 7000.0\nreference.offset_mm = 5.0\n"
        ),
    );
    assert_eq!(first_cycle_at(t_s, period), k);
    let sim = sim_trajectory(&equivalent, dir.path());
    assert_eq!(
        std::fs::read(out.join("trajectory.csv")).unwrap(),
        sim,
        "run with set at k = {k} == sim with its schedule"
    );
    let replay = assert_replays_exactly(&out);
    assert_eq!(replay["fins"][0]["live_changes"], 3, "{replay}");
}

#[test]
fn replay_reproduces_a_freerun_run_with_a_schedule_and_shows_another_gain_open_loop() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(
        dir.path(),
        "freerun",
        "[loop]\nduration_s = 4.0\n[plant]\nmode = \"freerun\"\n[[schedule]]\nt_s = 1.0\ncontroller.k = 80.0\nreference.frequency_hz = 0.4\n",
    );
    let out = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg_path, &out, &prefix("lfr")));
    let replay = assert_replays_exactly(&out);
    assert_eq!(replay["fins"][0]["live_changes"], 2, "{replay}");

    // Open loop: what k = 30 would have commanded on the same measurements.
    let other = dir.path().join("k30");
    let res = finstack(&["replay", "--set", "controller.k=30", "--out"]).arg(&other).arg(&out).output().unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let r = json(&other.join("replay.json"));
    let cycles = r["fins"][0]["cycles"].as_u64().unwrap();
    assert_eq!(cycles, replay["fins"][0]["cycles"].as_u64().unwrap());
    assert!(r["fins"][0]["differing"].as_u64().unwrap() > 0, "another gain commands otherwise: {r}");
    assert_eq!(r["set"][0], "controller.k=30");
    let csv = std::fs::read_to_string(other.join("replay.csv")).unwrap();
    assert_eq!(csv.lines().count() as u64, cycles + 1, "a row per cycle and the header");
    assert!(other.join("u.svg").is_file() && other.join("u.png").is_file());
    // A recording that does not hold what the controller ran with is caught: the same
    // recording with another k in its config.toml differs from the first cycle on, and the
    // replay says where, with the cycle's inputs (exit 1).
    let tampered = dir.path().join("tampered");
    std::fs::create_dir_all(&tampered).unwrap();
    for f in ["recording.mcap", "config.toml"] {
        std::fs::copy(out.join(f), tampered.join(f)).unwrap();
    }
    let text = std::fs::read_to_string(tampered.join("config.toml")).unwrap();
    let k_line = text.lines().find(|l| l.starts_with("k = ")).expect("config.toml names k").to_string();
    std::fs::write(tampered.join("config.toml"), text.replace(&k_line, "k = 51.0")).unwrap();
    let res = finstack(&["replay"]).arg(&tampered).output().unwrap();
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert_eq!(res.status.code(), Some(1), "{stdout}");
    let first_k = json(&out.join("replay").join("replay.json"))["fins"][0]["first_difference"].clone();
    assert!(first_k.is_null(), "the untouched run has no difference");
    let t = json(&tampered.join("replay").join("replay.json"));
    let first = &t["fins"][0]["first_difference"];
    assert!(stdout.contains(&format!("first difference at k = {}", first["k"])), "{stdout}");
    assert!(first["u_recorded_v"] != first["u_replayed_v"], "{first}");
    // A bad --set is a config error naming its rule.
    let res = finstack(&["replay", "--set", "controller.alpha=3"]).arg(&out).output().unwrap();
    assert_eq!(res.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&res.stderr).contains("controller.alpha = 3: must satisfy 0 < alpha < 1"));
}

#[test]
fn a_set_that_breaks_a_config_rule_is_refused_before_it_is_sent() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "rules", "");
    let step = write_cfg(dir.path(), "step", "[reference]\nkind = \"steps\"\nsteps = [[0.0, 10.0]]\n");
    for (cfg, arg, field, value, rule) in [
        (&cfg, "controller.alpha=1.5", "controller.alpha", "1.5", "must satisfy 0 < alpha < 1"),
        (&cfg, "controller.k=-3", "controller.k", "-3", "must satisfy k > 0"),
        (&cfg, "controller.k=fast", "controller.k", "fast", "must be a number"),
        (&cfg, "controller.stale_after_periods=2", "controller.stale_after_periods", "2", "is not a live parameter"),
        (&step, "reference.offset_mm=3", "reference.offset_mm", "3", "is live only for a sine reference"),
    ] {
        // No stack runs on this prefix: a refusal must come before any exchange.
        let res = finstack(&["set", "--ipc-prefix", &prefix("none"), "--timeout-ms", "100", "--config"])
            .arg(cfg)
            .arg(arg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(2), "{arg}: {err}");
        assert!(err.contains(&format!("{field} = {value}: {rule}")), "{arg}: {err}");
    }
}

#[test]
fn a_schedule_that_breaks_a_rule_names_field_value_and_rule() {
    let dir = tempfile::tempdir().unwrap();
    for (text, expected) in [
        ("[[schedule]]\nt_s = 99.0\ncontroller.k = 60.0\n", "schedule[0].t_s = 99: must satisfy 0 <= t_s <= loop.duration_s (10)"),
        ("[[schedule]]\nt_s = 1.0\ncontroller.stale_after_periods = 2\n", "schedule[0].controller.stale_after_periods = 2: is not a live parameter"),
        ("[[schedule]]\nt_s = 1.0\ncontroller.alpha = 2.0\n", "schedule[0].controller.alpha = 2: must satisfy 0 < alpha < 1"),
        ("[[schedule]]\nt_s = 1.0\nfin = 7\ncontroller.k = 60.0\n", "schedule[0].fin = 7: must be one of the stack's fins [0]"),
        ("[[schedule]]\nt_s = 1.0\n", "schedule[0] = {}: must set at least one live parameter"),
        (
            "[reference]\nkind = \"steps\"\nsteps = [[0.0, 10.0]]\n[[schedule]]\nt_s = 1.0\nreference.amplitude_mm = 3.0\n",
            "schedule[0].reference.amplitude_mm = 3: is live only for a sine reference",
        ),
    ] {
        let cfg = write_cfg(dir.path(), "bad", &format!("[loop]\nduration_s = 10.0\n{text}"));
        let res = finstack(&["check", "--config"]).arg(&cfg).output().unwrap();
        let err = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(2), "{text}: {err}");
        assert!(err.contains(expected), "{text}: {err}");
    }
}

#[test]
fn a_restarted_controller_takes_over_its_predecessors_live_parameters() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path =
        write_cfg(dir.path(), "restarted", "[loop]\nduration_s = 6.0\n[[schedule]]\nt_s = 1.0\ncontroller.k = 80.0\n");
    let out = dir.path().join("run");
    let pfx = prefix("lrs");
    let mut c = run_cmd(&cfg_path, &out, &pfx);
    c.args(["--fault", "kill:controller@3", "--fault", "restart:controller@3.5"]);
    let mut stack = Guard(c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));
    let set = finstack(&["set", "--ipc-prefix", &pfx, "--timeout-ms", "10000", "--config"])
        .arg(&cfg_path)
        .arg("controller.b0=7000")
        .output()
        .unwrap();
    assert!(set.status.success(), "{}", String::from_utf8_lossy(&set.stderr));
    let set_k = set_cycle(&String::from_utf8_lossy(&set.stdout));
    let status = wait_exit(&mut stack.0, Duration::from_secs(60));
    let mut err = String::new();
    if let Some(e) = stack.0.stderr.as_mut() {
        let _ = std::io::Read::read_to_string(e, &mut err);
    }
    assert!(status.success(), "{err}");
    assert!(err.contains("takes over its predecessor's live parameters"), "{err}");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let scheduled_k = first_cycle_at(cfg.schedule[0].t_s, cfg.loop_.period_s);
    assert!(set_k < scheduled_k, "the set came before the schedule's change at {scheduled_k}: {set_k}");

    // The second controller took over k from the schedule and b0 from the operator at once,
    // at the cycle it resumed at, and said so on /fin/0/params.
    let resumed_at = json(&out.join("controller.json"))["counters"]["resumed_at_k"].as_u64().expect("resumed");
    let mut resumed: Vec<(u64, u64, f64, u64)> = recorded_params(&out).into_iter().filter(|p| p.3 == 3).collect();
    resumed.sort_by_key(|p| p.1);
    assert_eq!(
        resumed,
        [(resumed_at, LiveParam::K.code().into(), 80.0, 3), (resumed_at, LiveParam::B0.code().into(), 7000.0, 3)]
    );
    assert!(!out.join("live-params.json").exists(), "the finished run removed its live parameters");
    // The summary lists every change of both controllers (the first, killed, left no report):
    // the operator's b0, the schedule's k, and the two taken over.
    let listed: Vec<(u64, String, f64, String)> = changes(&summary(&out));
    let want = [
        (set_k, "controller.b0".to_string(), 7000.0, "operator".to_string()),
        (scheduled_k, "controller.k".into(), 80.0, "schedule".into()),
        (resumed_at, "controller.k".into(), 80.0, "resumed".into()),
        (resumed_at, "controller.b0".into(), 7000.0, "resumed".into()),
    ];
    assert_eq!(listed, want);
    // ... and the replay, which re-seeds a fresh controller where the second took over,
    // reproduces every command of both.
    let replay = assert_replays_exactly(&out);
    assert_eq!(replay["fins"][0]["controllers"], 2, "{replay}");
}
