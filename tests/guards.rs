//! Every hop takes samples from its sender's node only (`finstack::stack::origin`): strangers
//! publishing with the stock `iox2` CLI on the fin's valve, state and control topics — under
//! the CLI's own node name, and under the name of the stack's valve driver, plant or operator
//! tool — move no emulated fin, feed no controller, retune nothing, and are counted.

use std::process::Stdio;
use std::time::Duration;

use crate::common::*;
use finstack::model::live::LiveParam;
use finstack::wire::samples::{
    control_commands, valve_flags, ControlSample, ParamValue, StateSample, ValveSample, MAX_PARAMS_PER_REQUEST,
};

#[test]
fn strangers_on_the_valve_state_and_control_topics_move_no_fin_feed_no_controller_and_retune_nothing() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "strangers", "[loop]\nduration_s = 4.0\n");
    let pfx = prefix("gs");
    let out = dir.path().join("run");
    let mut stack = Guard(run_cmd(&cfg_path, &out, &pfx).stdout(Stdio::null()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));

    // Full inflation of the lower chamber, as the valve driver would have applied it for a
    // command of the running cycles; and a measurement far from the fin, numbered far ahead
    // of the plant's (a stranger's sequence must not make the real plant's look backwards).
    let valve = ValveSample {
        command_k: 100,
        lower_v: 9.876,
        u_cmd_v: 9.876,
        source_id: 3,
        flags: valve_flags::FROM_COMMAND,
        ..Default::default()
    };
    let state = StateSample { seq: 999_999, k: 150, y_mm: 50.0, source_id: 1, ..Default::default() };
    // A live change that would retune the controller (k = 500) if it were taken.
    let mut params = [ParamValue::default(); MAX_PARAMS_PER_REQUEST];
    params[0] = ParamValue { param: LiveParam::K.code(), reserved: 0, value: 500.0 };
    let set = ControlSample {
        request_id: 77,
        command: control_commands::SET_PARAMS,
        n_params: 1,
        params,
        ..Default::default()
    };
    let (reps, every_ms) = (200u32, 2u32);
    let cli = |node| Iox2 { dir: dir.path(), prefix: &pfx, node };
    let publishers = [
        cli(None).publish("fin/0/valve", "finstack.ValveSample.v1", &valve, reps, every_ms),
        cli(Some("fin-valve-0")).publish("fin/0/valve", "finstack.ValveSample.v1", &valve, reps, every_ms),
        cli(None).publish("fin/0/state", "finstack.StateSample.v1", &state, reps, every_ms),
        cli(Some("fin-plant-0")).publish("fin/0/state", "finstack.StateSample.v1", &state, reps, every_ms),
        cli(None).publish("fin/0/control", "finstack.ControlSample.v3", &set, reps, every_ms),
        cli(Some("finstack-swap")).publish("fin/0/control", "finstack.ControlSample.v3", &set, reps, every_ms),
    ];
    for (i, p) in publishers.into_iter().enumerate() {
        finish_publisher(p, &format!("iox2 service publish #{i}"));
    }
    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());

    assert_eq!(
        std::fs::read(out.join("trajectory.csv")).unwrap(),
        sim_trajectory(&cfg_path, dir.path()),
        "no stranger's valve sample moved the emulated fin, no stranger's state fed the controller, no stranger's set retuned it"
    );
    let summary = json(&out.join("summary.json"));
    assert!(summary.get("live_changes").is_none(), "no live change was applied: {}", summary["live_changes"]);
    let faults = &summary["faults"];
    let sent = 2 * u64::from(reps);
    for hop in ["valve/fin-plant", "valve/fin-controller", "state/fin-controller", "control/fin-controller"] {
        let n = faults["foreign_publisher"][hop].as_u64().unwrap_or_else(|| panic!("{hop} counted: {faults}"));
        assert!(
            n > 0 && n <= sent,
            "{hop}: {n} foreign samples counted of {sent} sent: {}",
            faults["foreign_publisher"]
        );
    }
    // the logger recorded the strangers' requests too, apart from the fin's own, and counts
    // none of them as sent by the stack (the stock CLI keeps no tally)
    let foreign = faults["foreign_samples"]["control"].as_u64().unwrap_or(0);
    assert!(foreign > 0 && foreign <= sent, "control: {foreign} foreign samples recorded of {sent}: {faults}");
    assert_eq!(faults["recorded_samples"].get("control"), None, "{faults}");
    assert_eq!(faults["sent_samples"].get("control"), None, "{faults}");
    let rejected = &faults["rejected_states"];
    assert_eq!(rejected["sequence_backwards"].as_u64(), Some(0), "the plant's own states were all taken: {rejected}");
    assert_eq!(faults["invalid_valve_samples"].as_u64(), Some(0), "{faults}");
    // The plant emulator's own report says the same as the summary.
    let plant = json(&out.join("plant-1.json"));
    assert_eq!(plant["counters"]["foreign_publisher"], faults["foreign_publisher"]["valve/fin-plant"]);
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn a_registered_state_node_feeds_the_controller_and_an_unregistered_one_does_not() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // A lab's own driver for fin 0, started by hand under the node name it was registered
    // with; the stack's own plant does not run (`--plant hardware` is the real device: here
    // a stand-in config with no [hardware] process, so the controller waits for any source).
    let registered = "lab-driver-0";
    let cfg_path = write_cfg(
        dir.path(),
        "registered",
        &format!(
            "[loop]\nduration_s = 1.0\n[plant]\nmode = \"freerun\"\n[controller]\nstate_nodes = [\"{registered}\"]\n"
        ),
    );
    let pfx = prefix("gr");
    let out = dir.path().join("run");
    let args = [
        std::ffi::OsStr::new("--config"),
        cfg_path.as_os_str(),
        std::ffi::OsStr::new("--out"),
        out.as_os_str(),
        std::ffi::OsStr::new("--ipc-prefix"),
        std::ffi::OsStr::new(&pfx),
    ];
    let _valve = start_process("fin-valve", &args);
    // READY: its state subscriber exists, so every sample from now on reaches it.
    let mut controller = start_process("fin-controller", &args);
    // The unregistered stranger first, then the registered driver: only the second is used
    // (the CLI's samples carry no sample time, so the controller holds on them: what counts
    // here is whose samples it takes).
    let stranger = StateSample { seq: 0, k: 0, y_mm: 40.0, source_id: 7, ..Default::default() };
    let sent = 50;
    let cli = |node| Iox2 { dir: dir.path(), prefix: &pfx, node };
    let stray = cli(None).publish("fin/0/state", "finstack.StateSample.v1", &stranger, sent, 10);
    finish_publisher(stray, "the unregistered stranger");
    let driver = StateSample { seq: 0, k: 0, y_mm: 12.5, source_id: 9, ..Default::default() };
    let _lab = Guard(cli(Some(registered)).publish("fin/0/state", "finstack.StateSample.v1", &driver, 400, 5));
    // It started its loop only on a state it accepted: the registered driver's.
    assert!(wait_exit(&mut controller.0, Duration::from_secs(30)).success(), "the controller ran to its end");
    let c = json(&out.join("controller.json"));
    let counters = &c["counters"];
    assert_eq!(counters["rejected_states"]["foreign_publisher"].as_u64(), Some(u64::from(sent)), "{counters}");
    let received = counters["states_received"].as_u64().unwrap();
    assert!(received > u64::from(sent), "the registered driver's states were received: {counters}");
}
