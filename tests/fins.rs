//! The stingray's fins in one stack (`[fins] count`, `--fins N`): one controller process
//! steps every fin at each release, and still each fin is its own — its trajectory equals
//! `finstack sim`'s byte for byte, it tracks its own phase of the travelling wave, a dead
//! plant holds that fin only, and a swap moves that fin only. Real processes throughout;
//! every expected count comes from the config.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::common::*;
use finstack::config::Config;

fn run_cmd(cfg: &Path, out: &Path, pfx: &str) -> Command {
    let mut c = finstack(&["run", "--quiet", "--no-report", "--ipc-prefix", pfx, "--config"]);
    c.arg(cfg).arg("--out").arg(out);
    c
}

fn sim(cfg: &Path, out: &Path) {
    run_ok(finstack(&["sim", "--no-report", "--config"]).arg(cfg).arg("--out").arg(out));
}

fn trajectory(dir: &Path, fin: u32) -> Vec<u8> {
    let path = dir.join(finstack::data::summary::fin_trajectory_path(fin));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// (k, t_s, z_d, y) of each row of a trajectory file.
fn rows(csv: &[u8]) -> Vec<(u64, f64, f64, f64)> {
    let text = String::from_utf8_lossy(csv);
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name}"));
    let (k, t, zd, y) = (col("k"), col("t_s"), col("z_d_mm"), col("z_mm"));
    lines
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (v[k].parse().unwrap(), v[t].parse().unwrap(), v[zd].parse().unwrap(), v[y].parse().unwrap())
        })
        .collect()
}

#[test]
fn twelve_fins_in_lockstep_each_equal_to_sim_byte_for_byte() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "twelve", "[loop]\nduration_s = 3.0\n[fins]\ncount = 12\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let pfx = prefix("f12");
    let out = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg_path, &out, &pfx));
    sim(&cfg_path, &dir.path().join("sim"));
    for fin in cfg.fin_ids() {
        let run = trajectory(&out, fin);
        assert_eq!(run, trajectory(&dir.path().join("sim"), fin), "fin {fin}: run and sim differ");
        assert_eq!(rows(&run).len() as u64, cfg.loop_.cycles(), "fin {fin}: one row per cycle");
    }
    // no top-level trajectory for several fins; every fin in the summary, in order
    assert!(!out.join("trajectory.csv").exists());
    let summary = json(&out.join("summary.json"));
    let fins = summary["fins"].as_array().unwrap();
    let ids: Vec<u64> = fins.iter().map(|f| f["id"].as_u64().unwrap()).collect();
    assert_eq!(ids, cfg.fin_ids().iter().map(|&i| u64::from(i)).collect::<Vec<_>>());
    for f in fins {
        assert_eq!(f["cycles"].as_u64(), Some(cfg.loop_.cycles()), "{f}");
        assert_eq!(f["held_cycles"].as_u64(), Some(0), "{f}");
    }
    // one controller process: one release per cycle, N commands per release; a fin whose
    // state came late (a lockstep stall: a hold went out) runs that cycle at a later release
    // while the others go on, so each stall may add one release with a cycle of some fin
    let controller = json(&out.join("controller.json"));
    let stalls = controller["counters"]["lockstep_stalls"].as_u64().unwrap();
    let releases = controller["counters"]["cycles"].as_u64().unwrap();
    assert!(
        (cfg.loop_.cycles()..=cfg.loop_.cycles() + stalls).contains(&releases),
        "{releases} releases ran a cycle: {} cycles and {stalls} lockstep stalls",
        cfg.loop_.cycles()
    );
    assert_eq!(controller["fins"].as_array().unwrap().len(), cfg.fin_ids().len());
    let recorded = &summary["faults"]["recorded_samples"];
    assert_eq!(
        recorded["command"].as_u64(),
        Some(cfg.loop_.cycles() * u64::from(cfg.fins.count) + stalls),
        "one command per fin and cycle (plus a hold per lockstep stall)"
    );
    // a response is timed per release, so a stall's extra release has one too
    assert_eq!(summary["latency_ns"]["response"]["count"].as_u64(), Some(releases), "one response per release");
    // the stack's processes: one controller, one valve driver, one logger, a plant per fin
    let processes = summary["platform"]["processes"].as_object().unwrap();
    assert!(processes.contains_key("fin-controller") && processes.contains_key("fin-valve"));
    for fin in cfg.fin_ids() {
        assert!(out.join(format!("fins/{fin}/plant-1.json")).is_file(), "fin {fin}'s plant report");
    }
    finstack::wire::ipc::clean_up_domain(&pfx).unwrap();
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn each_fin_tracks_its_own_phase_of_the_travelling_wave() {
    let dir = tempfile::tempdir().unwrap();
    // the paper's 0.2 Hz sine, a quarter period per fin: fin i lags fin 0 by i · 1.25 s
    let cfg_path = write_cfg(dir.path(), "wave", "[fins]\ncount = 4\nphase_step_rad = 1.5707963267948966\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let finstack::ReferenceConfig::Sine { amplitude_mm, frequency_hz, phase_rad, offset_mm } = cfg.reference else {
        unreachable!()
    };
    let out = dir.path().join("sim");
    sim(&cfg_path, &out);
    let w = 2.0 * std::f64::consts::PI * frequency_hz;
    let fin0 = rows(&trajectory(&out, 0));
    for fin in cfg.fin_ids() {
        let r = rows(&trajectory(&out, fin));
        let phase = phase_rad - f64::from(fin) * cfg.fins.phase_step_rad;
        for &(_, t, zd, _) in &r {
            let want = offset_mm + amplitude_mm * (w * t + phase).sin();
            assert!((zd - want).abs() < 1e-9, "fin {fin} at t = {t}: z_d = {zd}, the wave says {want}");
        }
        // the fin follows its phase: y after 1 s lies within 5 mm of its own z_d, and its
        // delay against fin 0, found by shifting fin 0's y, is fin · phase_step / ω
        assert!(r.iter().filter(|row| row.1 >= 1.0).all(|row| (row.3 - row.2).abs() < 5.0), "fin {fin} tracks");
        let lag_s = f64::from(fin) * cfg.fins.phase_step_rad / w;
        let shift = (lag_s / cfg.loop_.period_s).round() as usize;
        let (best, _) = (0..fin0.len() / 2)
            .map(|s| {
                let err: f64 =
                    r[s..].iter().zip(&fin0).filter(|(a, _)| a.1 >= 1.0).map(|(a, b)| (a.3 - b.3).powi(2)).sum();
                (s, err / (r.len() - s) as f64)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        assert!(best.abs_diff(shift) <= 2, "fin {fin}: y lags fin 0 by {best} cycles, the wave says {shift}");
    }
}

#[test]
fn one_fins_plant_killed_holds_that_fin_only_and_the_others_stay_equal_to_sim() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "onedead", "[loop]\nduration_s = 4.0\n[fins]\ncount = 4\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let dead = 2;
    let pfx = prefix("fk");
    let out = dir.path().join("run");
    run_ok(run_cmd(&cfg_path, &out, &pfx).args(["--fault", &format!("kill:plant/{dead}@1.5")]));
    sim(&cfg_path, &dir.path().join("sim"));
    let summary = json(&out.join("summary.json"));
    let fins = summary["fins"].as_array().unwrap();
    for f in fins {
        let id = f["id"].as_u64().unwrap() as u32;
        let held = f["held_cycles"].as_u64().unwrap();
        if id == dead {
            // held from the kill to the end, less the stall periods before the hold
            let after_kill = ((cfg.loop_.duration_s - 1.5) / cfg.loop_.period_s) as u64;
            assert!(held > after_kill / 2 && held <= cfg.loop_.cycles(), "fin {id} held {held} cycles: {f}");
        } else {
            assert_eq!(held, 0, "fin {id} never held: {f}");
            assert_eq!(trajectory(&out, id), trajectory(&dir.path().join("sim"), id), "fin {id} is untouched");
        }
    }
    // the reaction is read from the dead fin's telemetry
    let reaction = &summary["faults"]["injected"][0];
    assert_eq!(reaction["fault"].as_str(), Some(format!("kill:plant/{dead}@1.5").as_str()));
    assert!(reaction["reaction"].as_str().unwrap().contains("holds"), "{reaction}");
    finstack::wire::ipc::clean_up_domain(&pfx).unwrap();
}

#[test]
fn a_swap_on_one_fin_moves_that_fin_only() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "oneswap", "[loop]\nduration_s = 5.0\n[fins]\ncount = 3\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let (fin, to) = (1u32, 7u32);
    let pfx = prefix("fs");
    let out = dir.path().join("run");
    let mut stack = Guard(run_cmd(&cfg_path, &out, &pfx).stdout(Stdio::null()).spawn().unwrap());
    wait_until("the controller", Duration::from_secs(30), || out.join("run-clock.json").is_file());
    // a second emulator for that fin alone, started by hand as a lab would
    let extra = dir.path().join("extra");
    let args: Vec<std::ffi::OsString> = vec![
        "--config".into(),
        cfg_path.clone().into(),
        "--out".into(),
        extra.into(),
        "--ipc-prefix".into(),
        pfx.clone().into(),
        "--fin".into(),
        fin.to_string().into(),
        "--source-id".into(),
        to.to_string().into(),
    ];
    let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let mut plant2 = start_process("fin-plant", &refs);
    std::thread::sleep(Duration::from_millis(300));
    let res = finstack(&["swap", "--ipc-prefix", &pfx, "--fin", &fin.to_string(), "--to", &to.to_string()])
        .arg("--config")
        .arg(&cfg_path)
        .output()
        .unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    assert!(String::from_utf8_lossy(&res.stdout).contains(&format!("fin {fin} now follows source {to}")));
    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());
    let controller = json(&out.join("controller.json"));
    for f in controller["fins"].as_array().unwrap() {
        let id = f["id"].as_u64().unwrap() as u32;
        let (following, switches) = if id == fin { (to, 1) } else { (cfg.plant.source_id, 0) };
        assert_eq!(f["following"].as_u64(), Some(u64::from(following)), "fin {id}: {f}");
        assert_eq!(f["counters"]["source_switches"].as_u64(), Some(switches), "fin {id}");
    }
    // in the recording, the last telemetry of each fin says where its state came from
    let recording = finstack::data::recording::read_run_recording(&out);
    for id in cfg.fin_ids() {
        let last = recording.iter().rev().find(|m| m.topic == "telemetry" && m.fin == Some(id)).unwrap();
        let want = if id == fin { to } else { cfg.plant.source_id };
        assert_eq!(last.u64("state_source_id"), u64::from(want), "fin {id}");
    }
    signal(&plant2.0, libc::SIGTERM);
    assert!(wait_exit(&mut plant2.0, Duration::from_secs(10)).success());
    finstack::wire::ipc::clean_up_domain(&pfx).unwrap();
}

#[test]
fn a_fault_on_a_fin_the_stack_does_not_drive_is_a_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "nofin", "[fins]\ncount = 2\n");
    let res =
        finstack(&["run", "--quiet", "--config"]).arg(&cfg_path).args(["--fault", "kill:plant/5@1"]).output().unwrap();
    assert_eq!(res.status.code(), Some(2), "{}", String::from_utf8_lossy(&res.stderr));
    assert!(String::from_utf8_lossy(&res.stderr).contains("fins 0..=1"), "{}", String::from_utf8_lossy(&res.stderr));
    let res = finstack(&["run", "--quiet", "--fins", "0"]).output().unwrap();
    assert_eq!(res.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&res.stderr).contains("fins.count = 0"),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
}
