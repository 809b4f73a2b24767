//! The followed source is state of the run, not of the process: a controller restarted after
//! a swap follows what its predecessor followed (`following.json` in the run directory), and
//! when that source is gone it holds and says why — it never falls back by itself.

use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use crate::common::*;
use finstack::wire::samples::command_flags;

/// `finstack run` of `cfg` with `faults`, its stderr captured.
fn run_with(cfg: &Path, out: &Path, pfx: &str, faults: &[&str]) -> Guard {
    let mut c = finstack(&["run", "--quiet", "--no-report", "--ipc-prefix", pfx, "--config"]);
    c.arg(cfg).arg("--out").arg(out);
    for f in faults {
        c.args(["--fault", f]);
    }
    Guard(c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap())
}

/// A second plant emulator, `source_id` 2, started by hand beside the run.
fn second_plant(cfg: &Path, dir: &Path, pfx: &str) -> Guard {
    let out = dir.join("plant2");
    let args: Vec<OsString> = vec![
        "--config".into(),
        cfg.into(),
        "--out".into(),
        out.into(),
        "--ipc-prefix".into(),
        pfx.into(),
        "--source-id".into(),
        "2".into(),
    ];
    let refs: Vec<&OsStr> = args.iter().map(OsString::as_os_str).collect();
    start_process("fin-plant", &refs)
}

fn swap_to(cfg: &Path, pfx: &str, to: u32) {
    let res =
        finstack(&["swap", "--ipc-prefix", pfx, "--to", &to.to_string()]).arg("--config").arg(cfg).output().unwrap();
    assert!(res.status.success(), "swap: {}", String::from_utf8_lossy(&res.stderr));
}

fn finish(mut stack: Guard) -> String {
    let status = wait_exit(&mut stack.0, Duration::from_secs(60));
    let mut err = String::new();
    if let Some(e) = stack.0.stderr.as_mut() {
        let _ = std::io::Read::read_to_string(e, &mut err);
    }
    assert!(status.success(), "finstack run: {status:?}\n{err}");
    err
}

/// The telemetry of the run, in cycle order, as (k, state_source_id, u_v, flags).
fn telemetry(out: &Path) -> Vec<(u64, u64, f64, u64)> {
    let mut rows: Vec<(u64, u64, f64, u64)> = topic(&mcap_messages(&out.join("recording.mcap")), "telemetry")
        .iter()
        .map(|t| {
            (
                t["k"].as_u64().unwrap(),
                t["state_source_id"].as_u64().unwrap(),
                t["u_v"].as_f64().unwrap(),
                t["flags"].as_u64().unwrap(),
            )
        })
        .collect();
    rows.sort_by_key(|r| r.0);
    rows
}

struct Scenario {
    dir: tempfile::TempDir,
    cfg: PathBuf,
    pfx: String,
    out: PathBuf,
}

/// A lockstep paper-sine run whose controller is killed at 3 s and restarted at 3.5 s, with
/// a second emulator started and swapped to before that.
fn swap_then_restart(tag: &str, before_restart: impl FnOnce(&mut Guard)) -> (Scenario, String, Guard) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), tag, "[loop]\nduration_s = 6.0\n");
    let pfx = prefix(tag);
    let out = dir.path().join("run");
    let stack = run_with(&cfg, &out, &pfx, &["kill:controller@3", "restart:controller@3.5"]);
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));
    let mut plant2 = second_plant(&cfg, dir.path(), &pfx);
    std::thread::sleep(Duration::from_millis(300));
    swap_to(&cfg, &pfx, 2);
    wait_until("the switch is persisted", Duration::from_secs(5), || {
        std::fs::read_to_string(out.join("following.json")).is_ok_and(|s| s.contains("\"0\":2"))
    });
    before_restart(&mut plant2);
    let err = finish(stack);
    (Scenario { dir, cfg, pfx, out }, err, plant2)
}

#[test]
fn a_controller_restarted_after_a_swap_follows_the_source_swapped_to() {
    let _g = serial();
    let (s, err, mut plant2) = swap_then_restart("fr", |_| {});
    signal(&plant2.0, libc::SIGTERM);
    assert!(wait_exit(&mut plant2.0, Duration::from_secs(10)).success(), "the second plant stops cleanly");
    // It outlived the run: the domain's last file is the test's to remove, as the launcher's.
    let _ = finstack::wire::ipc::remove_unused_domain(&s.pfx);
    let c = json(&s.out.join("controller.json"));
    let resumed = &c["resumed_following"];
    assert_eq!(resumed[0]["following"].as_u64(), Some(2), "the restarted controller followed source 2: {c}");
    assert_eq!(resumed[0]["delivering"].as_bool(), Some(true), "{resumed}");
    assert!(err.contains("fin 0 follows source 2, as before the restart"), "it said so: {err}");
    // From the swap on, no cycle used source 1 again — across the restart too.
    let rows = telemetry(&s.out);
    let swapped = rows.iter().position(|r| r.1 == 2).expect("cycles on source 2");
    let back = rows[swapped..].iter().find(|r| r.1 == 1);
    assert!(back.is_none(), "a cycle after the swap used source 1: {back:?}");
    let restart_k = c["counters"]["resumed_at_k"].as_u64().expect("the last controller resumed the run");
    assert!(rows.iter().any(|r| r.0 > restart_k && r.1 == 2), "the restarted controller tracked on source 2");
    // Two controller instances, one recording: the replay re-seeds the second as it started.
    let replay = assert_replays_exactly(&s.out);
    assert_eq!(replay["fins"][0]["controllers"], 2, "{replay}");
    assert!(!s.out.join("following.json").exists(), "the finished run removed its followed sources");
    drop(s.dir);
    assert_eq!(shm_left(&s.pfx), Vec::<String>::new());
    let _ = s.cfg;
}

#[test]
fn a_controller_restarted_after_its_source_died_holds_and_says_why() {
    let _g = serial();
    // Source 2 dies after the swap and before the restart: the restarted controller must not
    // fall back to source 1, which still delivers.
    let (s, err, _) = swap_then_restart("fg", |plant2: &mut Guard| {
        finstack::ops::child::kill(&mut plant2.0);
    });
    let c = json(&s.out.join("controller.json"));
    let resumed = &c["resumed_following"];
    assert_eq!(resumed[0]["following"].as_u64(), Some(2), "{c}");
    assert_eq!(resumed[0]["delivering"].as_bool(), Some(false), "{resumed}");
    assert!(err.contains("source 2 has not delivered a state: holding (u = 0)"), "it said why it holds: {err}");
    let restart_k = c["counters"]["resumed_at_k"].as_u64().expect("the last controller resumed the run");
    let after: Vec<_> = telemetry(&s.out).into_iter().filter(|r| r.0 >= restart_k).collect();
    assert!(!after.is_empty(), "the restarted controller ran cycles");
    let hold = u64::from(command_flags::HOLD);
    assert!(
        after.iter().all(|r| r.3 & hold != 0 && r.2 == 0.0 && r.1 != 1),
        "every cycle after the restart held at u = 0 without source 1: {:?}",
        after.iter().find(|r| r.3 & hold == 0 || r.2 != 0.0 || r.1 == 1)
    );
    let _ = (s.dir, s.cfg);
    assert_eq!(shm_left(&s.pfx), Vec::<String>::new());
}
