//! Operations that must not hurt a running fin: the launcher starts its services from its own
//! executable, one stack per fin, only the fin's controller drives its valves, a swap to a
//! source that is not delivering is refused, a restarted controller resumes the run, and an
//! unprivileged run warns and works. Real processes throughout; wherever a lockstep run
//! allows, the fin's safety is shown as `finstack run` ≡ `finstack sim`, byte for byte.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::common::*;
use finstack::config::Config;
use finstack::wire::ipc::Ipc;
use finstack::wire::samples::{valve_flags, CommandSample, TelemetrySample};

/// Pids of the processes whose name (`/proc/<pid>/comm`) is `comm`.
fn pids_named(comm: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        if std::fs::read_to_string(e.path().join("comm")).is_ok_and(|c| c.trim() == comm) {
            pids.push(pid);
        }
    }
    pids
}

/// Pids of the stack processes named `comm` that write to the run directory `out`.
fn stack_pids(comm: &str, out: &Path) -> Vec<u32> {
    let out = out.to_string_lossy().into_owned();
    pids_named(comm)
        .into_iter()
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline")).is_ok_and(|c| String::from_utf8_lossy(&c).contains(&out))
        })
        .collect()
}

/// A second plant emulator (`source_id` 2) beside the stack's, started by hand.
fn second_emulator(cfg: &Path, out: &Path, pfx: &str) -> Guard {
    let args = ["--config".as_ref(), cfg.as_os_str(), "--out".as_ref(), out.as_os_str()];
    start_process(
        "fin-plant",
        &[&args[..], &["--ipc-prefix".as_ref(), pfx.as_ref(), "--source-id".as_ref(), "2".as_ref()]].concat(),
    )
}

#[test]
fn the_launcher_runs_every_service_from_its_own_executable_alone() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // `finstack` alone in a folder: no fin-* binary beside it to start (or to start stale).
    let lone = dir.path().join("bin").join("finstack");
    std::fs::create_dir_all(lone.parent().unwrap()).unwrap();
    std::fs::copy(env!("CARGO_BIN_EXE_finstack"), &lone).unwrap();
    let cfg = write_cfg(dir.path(), "lone", "[loop]\nduration_s = 2.0\n");
    let pfx = prefix("lo");
    let out = dir.path().join("run");
    let mut child = Guard(
        Command::new(&lone)
            .args(["run", "--quiet", "--no-report", "--ipc-prefix", &pfx, "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&out)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Each service names itself, and each is the copied executable.
    for name in ["fin-controller", "fin-valve", "fin-plant", "fin-logger"] {
        wait_until(name, Duration::from_secs(30), || {
            pids_named(name).iter().any(|pid| std::fs::read_link(format!("/proc/{pid}/exe")).is_ok_and(|e| e == lone))
        });
    }
    assert!(wait_exit(&mut child.0, Duration::from_secs(60)).success());
    assert_eq!(std::fs::read(out.join("trajectory.csv")).unwrap(), sim_trajectory(&cfg, dir.path()));
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn a_second_stack_on_the_same_fin_is_refused_before_anything_joins() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "owner", "[loop]\nduration_s = 4.0\n");
    let pfx = prefix("2s");
    let first_out = dir.path().join("first");
    let mut first = Guard(run_cmd(&cfg, &first_out, &pfx).stdout(Stdio::null()).spawn().unwrap());
    wait_for_file(&first_out.join("trajectory.csv"), 2000, Duration::from_secs(30));

    let second_out = dir.path().join("second");
    let second = run_cmd(&cfg, &second_out, &pfx).output().unwrap();
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("fin 0") && stderr.contains("owned by another stack"), "{stderr}");
    assert!(stderr.contains("finstack run"), "the refusal says who holds the fin: {stderr}");
    let written: Vec<_> =
        std::fs::read_dir(&second_out).map(|rd| rd.flatten().map(|e| e.file_name()).collect()).unwrap_or_default();
    assert!(written.is_empty(), "the refused stack wrote nothing and started nothing: {written:?}");

    // The same fin on another prefix is another stack's business: no claim conflict.
    let other =
        run_cmd(&write_cfg(dir.path(), "other", "[loop]\nduration_s = 0.5\n"), &dir.path().join("o"), &prefix("2t"))
            .output()
            .unwrap();
    assert!(other.status.success(), "{}", String::from_utf8_lossy(&other.stderr));

    assert!(wait_exit(&mut first.0, Duration::from_secs(60)).success());
    assert_eq!(
        std::fs::read(first_out.join("trajectory.csv")).unwrap(),
        sim_trajectory(&cfg, dir.path()),
        "the running fin was not touched"
    );
    // The claim died with the stack: the fin can be run again at once.
    run_ok(&mut run_cmd(
        &write_cfg(dir.path(), "again", "[loop]\nduration_s = 0.5\n"),
        &dir.path().join("again"),
        &pfx,
    ));
}

#[test]
fn samples_of_a_foreign_publisher_never_reach_the_valves_or_the_trajectory() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "foreign", "[loop]\nduration_s = 3.0\n");
    let pfx = prefix("fp");
    let out = dir.path().join("run");
    let mut stack = Guard(run_cmd(&cfg_path, &out, &pfx).stdout(Stdio::null()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));

    // A stranger on the fin's command topic: full-scale commands at 1 kHz for 0.3 s; and on
    // its telemetry, rows that would put the fin at 999 mm (a second controller elsewhere,
    // relayed by a tunnel, looks the same).
    let stranger = Ipc::open(&pfx, "stranger", 0).unwrap();
    let publisher = stranger.publisher::<CommandSample>().unwrap();
    let telemetry = stranger.publisher::<TelemetrySample>().unwrap();
    let sent = 300u64;
    for i in 0..sent {
        let c = CommandSample { seq: i, k: i, u_v: 10.0, source_id: 1, ..Default::default() };
        publisher.publish(c).unwrap();
        let t = TelemetrySample { seq: i, k: i, y_mm: 999.0, source_id: 1, ..Default::default() };
        telemetry.publish(t).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    drop((publisher, telemetry));
    drop(stranger);
    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());

    let summary = json(&out.join("summary.json"));
    let foreign = summary["faults"]["rejected_commands_by_reason"]["foreign_publisher"].as_u64().unwrap();
    assert!(foreign > 0 && foreign <= sent, "foreign commands counted by reason: {foreign} of {sent}");
    assert_eq!(
        std::fs::read(out.join("trajectory.csv")).unwrap(),
        sim_trajectory(&cfg_path, dir.path()),
        "no foreign command reached the valves, no foreign telemetry the trajectory"
    );
    // the logger recorded the stranger's telemetry as its own publisher's and counted it
    let logger = json(&out.join("logger.json"));
    let foreign_rows = logger["foreign_telemetry"].as_u64().unwrap_or(0);
    assert!(foreign_rows > 0 && foreign_rows <= sent, "foreign telemetry counted: {foreign_rows} of {sent}");
    let publishers = logger["topics"]["telemetry"].as_array().map_or(0, Vec::len);
    assert_eq!(publishers, 2, "the recording keeps both publishers' telemetry apart: {}", logger["topics"]);
    // Foreign commands never feed the watchdog, and they never trip it either. The watchdog
    // trips when the *controller* is silent for `watchdog_periods`: after the run's last cycle
    // (the valve driver outlives the controller by the launcher's shutdown, which takes more
    // than three periods on a loaded machine), or when the host deschedules the controller's
    // vCPU that long, and then the controller's own counters show it (a late wake-up: a miss
    // or a skipped period). Only a trip during the run without such a stall would be the
    // stranger's doing; the recording says when each vent was.
    let d = &summary["deadline"];
    let controller_stalled = d["response_misses"].as_u64() != Some(0) || d["skipped_periods"].as_u64() != Some(0);
    let recording = finstack::data::recording::read_run_recording(&out);
    let last_command_ns = recording.iter().filter(|m| m.topic == "command").map(|m| m.u64("written_ns")).max().unwrap();
    let vents_in_run: Vec<u64> = recording
        .iter()
        .filter(|m| m.topic == "valve" && m.u64("flags") & u64::from(valve_flags::WATCHDOG_VENTED) != 0)
        .map(|m| m.u64("applied_ns"))
        .filter(|t| *t < last_command_ns)
        .collect();
    let trips = summary["faults"]["watchdog_trips"].as_u64().unwrap();
    assert!(trips as usize >= vents_in_run.len().min(1), "a vent in the recording is a counted trip");
    assert!(
        vents_in_run.is_empty() || controller_stalled,
        "watchdog vents during the run with no controller stall (at {vents_in_run:?}, last command at {last_command_ns}): {d}"
    );
}

#[test]
fn a_swap_to_a_source_that_is_not_delivering_is_refused_and_the_fin_stays_controlled() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "badswap", "[loop]\nduration_s = 4.0\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let pfx = prefix("obs");
    let out = dir.path().join("run");
    let mut stack = Guard(run_cmd(&cfg_path, &out, &pfx).stdout(Stdio::null()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));

    let swap = |to: &str| finstack(&["swap", "--ipc-prefix", &pfx, "--to", to]).output().unwrap();
    // No such source at all.
    let res = swap("7");
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("refused") && stderr.contains("no valid state sample from source 7"), "{stderr}");
    assert!(stderr.contains("keeps following source 1"), "{stderr}");

    // A source that delivered, then died: stale.
    let second = dir.path().join("second");
    let mut plant2 = second_emulator(&cfg_path, &second, &pfx);
    std::thread::sleep(Duration::from_millis(200));
    signal(&plant2.0, libc::SIGKILL);
    let _ = plant2.0.wait();
    let stale_after = Duration::from_secs_f64(f64::from(cfg.controller.stale_after_periods) * cfg.loop_.period_s);
    std::thread::sleep(stale_after * 3);
    let res = swap("2");
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("source 2's newest valid state is") && stderr.contains("old"), "{stderr}");

    // The source it already follows.
    let res = swap("1");
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    assert!(String::from_utf8_lossy(&res.stdout).contains("already follows source 1"));

    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());
    let summary = json(&out.join("summary.json"));
    assert_eq!(summary["faults"]["source_switches"].as_u64(), Some(0));
    assert_eq!(summary["faults"]["refused_swaps"].as_u64(), Some(2));
    assert!(summary["tracking"]["rms_error_after_1s_mm"].is_f64(), "figures stay numbers: {}", summary["tracking"]);
    assert_eq!(
        std::fs::read(out.join("trajectory.csv")).unwrap(),
        sim_trajectory(&cfg_path, dir.path()),
        "the refused swaps never touched the fin"
    );
}

#[test]
fn a_restarted_controller_resumes_the_run_instead_of_starting_again() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "resume", "[loop]\nduration_s = 4.0\n");
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let pfx = prefix("ors");
    let out = dir.path().join("run");
    let res = run_cmd(&cfg_path, &out, &pfx)
        .args(["--fault", "kill:controller@1.5", "--fault", "restart:controller@2"])
        .output()
        .unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let controller = json(&out.join("controller.json"));
    let resumed_at = controller["counters"]["resumed_at_k"].as_u64().expect("the second controller resumed");
    let last_k = cfg.loop_.last_k();
    assert!(resumed_at > 0 && resumed_at < last_k, "resumed mid-run at k = {resumed_at} of {last_k}");
    // The second instance ran only the rest of the run: from resumed_at to the same last k.
    let cycles = controller["counters"]["cycles"].as_u64().unwrap();
    assert!(cycles <= last_k - resumed_at + 1, "{cycles} cycles after resuming at {resumed_at}");
    let rows =
        finstack::read_trajectory(std::io::BufReader::new(std::fs::File::open(out.join("trajectory.csv")).unwrap()))
            .unwrap();
    assert_eq!(rows.last().unwrap().k, last_k, "the run ends at its own end");
    let reference = finstack::Reference::from(&cfg.reference);
    for r in &rows {
        assert_eq!(
            r.z_d_mm,
            reference.at_sample(r.k, cfg.loop_.period_s),
            "z_d follows the run's clock at k = {}",
            r.k
        );
    }
    assert!(!out.join(finstack::data::run_state::RUN_CLOCK_FILE).exists(), "the finished run removed its clock");
    let summary = json(&out.join("summary.json"));
    assert!(summary["tracking"]["rms_error_after_1s_mm"].is_f64(), "{}", summary["tracking"]);
}

#[test]
fn without_privileges_the_stack_warns_and_runs_and_require_rt_refuses_with_exit_2() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let pfx = prefix("np");
    // Root without CAP_SYS_NICE and CAP_IPC_LOCK, with the ordinary 8 MiB memlock limit and no
    // real-time priority: what an unprivileged user gets.
    let unprivileged = |args: &[&std::ffi::OsStr]| {
        let mut c = Command::new("prlimit");
        c.args([
            "--memlock=8388608",
            "--rtprio=0",
            "--",
            "setpriv",
            "--bounding-set=-sys_nice,-ipc_lock",
            "--inh-caps=-all",
        ])
        .arg(env!("CARGO_BIN_EXE_finstack"))
        .args(args);
        c
    };
    let cfg = write_cfg(dir.path(), "plain", "[loop]\nduration_s = 1.0\n");
    let out = dir.path().join("plain");
    let res = unprivileged(&[
        "run".as_ref(),
        "--quiet".as_ref(),
        "--no-report".as_ref(),
        "--ipc-prefix".as_ref(),
        pfx.as_ref(),
        "--config".as_ref(),
        cfg.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ])
    .output()
    .unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(res.status.success(), "{stderr}");
    assert!(stderr.contains("WARNING") && stderr.contains("SCHED_FIFO"), "{stderr}");
    assert!(stderr.contains("RLIMIT_MEMLOCK"), "{stderr}");
    let summary = json(&out.join("summary.json"));
    let controller = &summary["platform"]["processes"]["fin-controller"];
    assert_eq!(controller["policy"], "SCHED_OTHER");
    assert_eq!(controller["mlockall"], false, "not claimed as fully locked");
    assert_eq!(std::fs::read(out.join("trajectory.csv")).unwrap(), sim_trajectory(&cfg, dir.path()));

    let strict = write_cfg(dir.path(), "strict", "[loop]\nduration_s = 1.0\n[rt]\nrequire_rt = true\n");
    let strict_out = dir.path().join("strict");
    let res = unprivileged(&[
        "run".as_ref(),
        "--quiet".as_ref(),
        "--ipc-prefix".as_ref(),
        pfx.as_ref(),
        "--config".as_ref(),
        strict.as_os_str(),
        "--out".as_ref(),
        strict_out.as_os_str(),
    ])
    .output()
    .unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(2), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "one clear line: {stderr}");
    assert!(stderr.contains("require_rt") && stderr.contains("CAP_SYS_NICE"), "{stderr}");
    assert!(!strict_out.join("controller.json").exists(), "nothing started");
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn a_swap_after_a_controller_restart_works_the_new_controller_drives_the_valves() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "reswap", "[loop]\nduration_s = 5.0\n");
    let pfx = prefix("rw");
    let out = dir.path().join("run");
    let mut stack = Guard(
        run_cmd(&cfg_path, &out, &pfx)
            .args(["--fault", "kill:controller@1", "--fault", "restart:controller@1.5"])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // wait for the restarted controller, then bring a second emulator
    wait_until("the first controller", Duration::from_secs(30), || stack_pids("fin-controller", &out).len() == 1);
    let first = stack_pids("fin-controller", &out)[0];
    wait_until("the restarted controller", Duration::from_secs(30), || {
        stack_pids("fin-controller", &out).iter().any(|&p| p != first)
    });
    std::thread::sleep(Duration::from_millis(500));
    let mut plant2 = second_emulator(&cfg_path, &out, &pfx);
    std::thread::sleep(Duration::from_millis(200));
    let res = finstack(&["swap", "--ipc-prefix", &pfx, "--to", "2"]).output().unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());
    let summary = json(&out.join("summary.json"));
    assert_eq!(summary["faults"]["source_switches"].as_u64(), Some(1));
    assert_eq!(summary["faults"]["rejected_commands_by_reason"]["foreign_publisher"].as_u64(), Some(0));
    // the valve driver applied the restarted controller's commands up to the end
    let valve = json(&out.join("valve.json"));
    let controller = json(&out.join("controller.json"));
    let cycles = controller["counters"]["cycles"].as_u64().unwrap();
    assert!(valve["counters"]["applied"].as_u64().unwrap() >= cycles, "{valve}");
    let last = topic(&mcap_messages(&out.join("recording.mcap")), "telemetry").last().cloned().unwrap();
    assert_eq!(last["state_source_id"].as_u64(), Some(2), "the run ended on the swapped-to source");
    signal(&plant2.0, libc::SIGTERM);
    assert!(wait_exit(&mut plant2.0, Duration::from_secs(10)).success());
    finstack::wire::ipc::clean_up_domain(&pfx).unwrap();
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn a_lockstep_stall_holds_the_valves_and_keeps_run_equal_to_sim() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // stale_after_periods is wide, so that a stopped plant is a stall, never a hold
    let cfg_path = write_cfg(dir.path(), "stall", "[loop]\nduration_s = 3.0\n[controller]\nstale_after_periods = 50\n");
    let pfx = prefix("st");
    let out = dir.path().join("run");
    let mut stack = Guard(run_cmd(&cfg_path, &out, &pfx).stdout(Stdio::null()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));
    let plant = stack_pids("fin-plant", &out);
    assert_eq!(plant.len(), 1, "{plant:?}");
    for _ in 0..3 {
        // SAFETY: plain kill(2) on the stack's plant.
        unsafe { libc::kill(plant[0] as i32, libc::SIGSTOP) };
        std::thread::sleep(Duration::from_millis(60));
        unsafe { libc::kill(plant[0] as i32, libc::SIGCONT) };
        std::thread::sleep(Duration::from_millis(300));
    }
    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());
    let controller = json(&out.join("controller.json"));
    let stalls = controller["counters"]["lockstep_stalls"].as_u64().unwrap();
    assert!(stalls >= 3, "the stopped plant stalled the loop ({stalls} stalls)");
    let messages = mcap_messages(&out.join("recording.mcap"));
    let stall = u64::from(finstack::wire::samples::command_flags::LOCKSTEP_STALL);
    let hold = u64::from(finstack::wire::samples::command_flags::HOLD);
    let stall_commands: Vec<_> =
        topic(&messages, "command").into_iter().filter(|c| c["flags"].as_u64().unwrap() & stall != 0).collect();
    assert_eq!(stall_commands.len() as u64, stalls, "one hold command per stalled release");
    assert!(stall_commands.iter().all(|c| c["u_v"].as_f64() == Some(0.0) && c["flags"].as_u64().unwrap() & hold != 0));
    assert_eq!(
        std::fs::read(out.join("trajectory.csv")).unwrap(),
        sim_trajectory(&cfg_path, dir.path()),
        "stalls never step the lockstep plant"
    );
}

#[test]
fn a_management_segment_another_iceoryx2_application_made_is_left_alone() {
    use iceoryx2::prelude::*;
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let pfx = prefix("fo");
    // Another application (not finstack) creates the prefix's management segment first.
    let cfg = finstack::wire::ipc::iceoryx2_config(&pfx).unwrap();
    let node = NodeBuilder::new().config(&cfg).create::<ipc::Service>().unwrap();
    drop(node);
    assert!(finstack::wire::ipc::domain_exists(&pfx));
    run_ok(&mut run_cmd(&write_cfg(dir.path(), "guest", "[loop]\nduration_s = 0.5\n"), &dir.path().join("r"), &pfx));
    assert!(finstack::wire::ipc::domain_exists(&pfx), "finstack left the other application's segment in place");
    // ... and on a prefix of its own, a run leaves nothing (the other tests check that too).
    finstack::wire::ipc::remove_unused_domain(&pfx).unwrap();
    assert!(!finstack::wire::ipc::domain_exists(&pfx));
}
