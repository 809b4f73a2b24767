//! The live view in Foxglove (`finstack run --foxglove`, `finstack foxglove --connect`),
//! checked with an independent client in Python (`tests/foxglove_client.py`: PyPI
//! `websockets` and `mcap-ros2-support`, written from the published foxglove.websocket.v1
//! spec): the advertised channels and their schemas, the decoded telemetry against the run's
//! own `trajectory.csv` (every float exactly), deadline misses as they happen, foreign
//! samples dropped, a read-only server bound to localhost, and the same view fed from a
//! remote stack's Zenoh bridge. No latency is asserted.

use std::collections::{BTreeMap, BTreeSet};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use crate::common::*;
use finstack::wire::encoding::{ros2msg_schema, Encodable};
use finstack::wire::samples::{
    command_flags, CommandSample, ParamSample, StallSample, StateSample, TelemetrySample, ValveSample,
};

fn client_script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/foxglove_client.py")
}

/// A process whose stderr lines are collected by a thread; the `serving ws://…` URL is sent
/// on as soon as it is printed.
struct Watched {
    guard: Guard,
    url: mpsc::Receiver<String>,
    stderr: std::thread::JoinHandle<String>,
}

fn watch(mut cmd: Command) -> Watched {
    cmd.stdout(Stdio::null()).stderr(Stdio::piped());
    let mut child = finstack::ops::child::spawn(&mut cmd, finstack::ops::child::Signal::KILL).unwrap();
    let err = child.stderr.take().unwrap();
    let (tx, url) = mpsc::channel();
    let stderr = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(err).lines().map_while(Result::ok) {
            if let Some(u) = line.split("serving ").nth(1).filter(|u| u.starts_with("ws://")) {
                let _ = tx.send(u.trim().to_string());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    Watched { guard: Guard(child), url, stderr }
}

impl Watched {
    fn url(&self) -> String {
        self.url.recv_timeout(Duration::from_secs(30)).expect("a `serving ws://HOST:PORT` line on stderr")
    }

    /// Waits for the exit, which must be a success; returns stderr.
    fn finish(mut self, what: &str) -> String {
        let status = wait_exit(&mut self.guard.0, Duration::from_secs(90));
        let stderr = self.stderr.join().unwrap();
        assert!(status.success(), "{what} failed ({status}): {stderr}");
        stderr
    }
}

/// The Python client, started now.
fn client(url: &str, args: &[&str]) -> Child {
    let mut c = Command::new(python());
    c.arg(client_script()).arg(url).args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    c.spawn().unwrap_or_else(|e| panic!("cannot run {} (set FINSTACK_PYTHON): {e}", python()))
}

/// The client's JSON lines, once it exited successfully.
fn client_lines(child: Child) -> Vec<serde_json::Value> {
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("ModuleNotFoundError"),
        "{} lacks the client's modules: {stderr}\nInstall them: .ci/venv/bin/pip install websockets mcap-ros2-support, \
         then FINSTACK_PYTHON=.ci/venv/bin/python (bash .ci/run does this)",
        python()
    );
    assert!(out.status.success(), "the Python client failed: {stderr}");
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

/// The messages of `topic` the client printed.
fn messages<'a>(lines: &'a [serde_json::Value], topic: &str) -> Vec<&'a serde_json::Value> {
    lines.iter().filter(|l| l["topic"] == topic).collect()
}

/// `trajectory.csv`'s rows by k: the fields as f64 (k, t_s, z_d_mm, z_mm, z1_hat_mm, z2_hat,
/// u_v, r_mm).
fn trajectory(path: &Path) -> BTreeMap<u64, Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            (v[0] as u64, v)
        })
        .collect()
}

/// Every decoded telemetry message equals the run's row of its k, every float exactly.
fn assert_telemetry_is_the_trajectory(telemetry: &[&serde_json::Value], rows: &BTreeMap<u64, Vec<f64>>) {
    assert!(!telemetry.is_empty(), "no telemetry reached the client");
    // the CSV's columns after k, by their serde (and schema) names
    let fields = ["t_s", "z_d_mm", "z_mm", "z1_hat_mm", "z2_hat", "u_v", "r_mm"];
    for m in telemetry {
        let msg = &m["msg"];
        let k = msg["k"].as_u64().unwrap();
        let row = rows.get(&k).unwrap_or_else(|| panic!("k = {k} is not in trajectory.csv"));
        for (i, f) in fields.iter().enumerate() {
            let live = msg[f].as_f64().unwrap_or_else(|| panic!("{f} of k = {k}: {msg}"));
            assert_eq!(
                live.to_bits(),
                row[i + 1].to_bits(),
                "k = {k}, {f}: live {live:?}, trajectory {:?}",
                row[i + 1]
            );
        }
    }
    // the log time is the sample's own stamp, on the wall clock: one offset for all
    let offsets: BTreeSet<i128> = telemetry
        .iter()
        .map(|m| m["log_time"].as_u64().unwrap() as i128 - m["msg"]["publish_ns"].as_u64().unwrap() as i128)
        .collect();
    assert_eq!(offsets.len(), 1, "log time = publish_ns + one epoch offset: {offsets:?}");
}

const CFG: &str = "[loop]\nduration_s = 6.0\n[controller]\nstale_after_periods = 50\n[valve]\nwatchdog_periods = 50\n";

#[test]
fn a_run_serves_every_topic_to_a_foxglove_client_and_its_telemetry_is_the_trajectory() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "fox1", CFG);
    let cfg = finstack::config::Config::load(Some(&cfg_path)).unwrap();
    let pfx = prefix("fx1");
    let out = dir.path().join("run");
    // a stall of the controller's own: deadline misses to watch as they happen
    let mut run = run_cmd(&cfg_path, &out, &pfx);
    run.args(["--foxglove", "127.0.0.1:0", "--fault", "stall:controller@2.5+35ms"]);
    let run = watch(run);
    let url = run.url();
    assert!(url.starts_with("ws://127.0.0.1:") && !url.ends_with(":0"), "the bound port is printed: {url}");
    let topics = ["/fin/0/telemetry", "/fin/0/state", "/fin/0/command", "/fin/0/deadline_miss"];
    let lines = client_lines(client(&url, &["view", "4.5", &topics.join(",")]));
    run.finish("finstack run --foxglove");

    // serverInfo: read-only, no capability at all
    let head = &lines[0];
    assert_eq!(head["serverInfo"]["capabilities"], serde_json::json!([]), "{}", head["serverInfo"]);
    // the SDK speaks the protocol under its new name (docs/foxglove.md)
    assert_eq!(head["subprotocol"], "foxglove.sdk.v1");
    // every fin topic, the deadline misses and each stack core's stalls, CDR with the
    // recording's ros2msg schemas
    let channels: BTreeMap<String, &serde_json::Value> =
        head["channels"].as_array().unwrap().iter().map(|c| (c["topic"].as_str().unwrap().to_string(), c)).collect();
    let mut expected: Vec<(String, &str, String)> = vec![
        ("/fin/0/state".into(), StateSample::MESSAGE_TYPE, ros2msg_schema::<StateSample>()),
        ("/fin/0/command".into(), CommandSample::MESSAGE_TYPE, ros2msg_schema::<CommandSample>()),
        ("/fin/0/valve".into(), ValveSample::MESSAGE_TYPE, ros2msg_schema::<ValveSample>()),
        ("/fin/0/telemetry".into(), TelemetrySample::MESSAGE_TYPE, ros2msg_schema::<TelemetrySample>()),
        ("/fin/0/params".into(), ParamSample::MESSAGE_TYPE, ros2msg_schema::<ParamSample>()),
        ("/fin/0/deadline_miss".into(), TelemetrySample::MESSAGE_TYPE, ros2msg_schema::<TelemetrySample>()),
    ];
    for core in cfg.rt.stack_cores() {
        expected.push((format!("/host/{core}/stall"), StallSample::MESSAGE_TYPE, ros2msg_schema::<StallSample>()));
    }
    assert_eq!(channels.len(), expected.len(), "{:?}", channels.keys());
    for (topic, name, schema) in &expected {
        let c = channels.get(topic).unwrap_or_else(|| panic!("{topic} advertised: {:?}", channels.keys()));
        assert_eq!(c["encoding"], "cdr", "{c}");
        assert_eq!(c["schemaEncoding"], "ros2msg", "{c}");
        assert_eq!(c["schemaName"], *name, "{c}");
        assert_eq!(c["schema"].as_str(), Some(schema.as_str()), "{c}");
    }

    // the decoded telemetry is the run's trajectory, row for row, float for float
    let rows = trajectory(&out.join("trajectory.csv"));
    let telemetry = messages(&lines, "/fin/0/telemetry");
    assert_telemetry_is_the_trajectory(&telemetry, &rows);
    assert!(!messages(&lines, "/fin/0/state").is_empty() && !messages(&lines, "/fin/0/command").is_empty());
    // deadline misses as they happen: exactly the flagged cycles of the telemetry received
    let misses: BTreeSet<u64> =
        messages(&lines, "/fin/0/deadline_miss").iter().map(|m| m["msg"]["k"].as_u64().unwrap()).collect();
    let flagged: BTreeSet<u64> = telemetry
        .iter()
        .filter(|m| m["msg"]["flags"].as_u64().unwrap() & u64::from(command_flags::DEADLINE_MISS) != 0)
        .map(|m| m["msg"]["k"].as_u64().unwrap())
        .collect();
    assert!(!misses.is_empty(), "the controller's stall missed a deadline, served on /fin/0/deadline_miss");
    assert_eq!(misses, flagged, "deadline_miss carries every flagged cycle, and only those");

    // foxglove.json counts what it served
    let report = json(&out.join("foxglove.json"));
    assert_eq!(report["finished"], true, "{report}");
    assert_eq!(report["url"].as_str(), Some(url.as_str()), "{report}");
    assert!(report["clients_seen"].as_u64().unwrap() >= 1, "{report}");
    let served = report["channels"]["/fin/0/telemetry"]["served"].as_u64().unwrap();
    assert!(served >= telemetry.len() as u64, "{report}");
    assert_eq!(report["foreign_dropped"].as_u64(), Some(0), "{report}");
    // an ordinary process on the I/O core, never the controller's
    assert_eq!(report["rt"]["policy"], "SCHED_OTHER", "{report}");
    assert_eq!(report["rt"]["core"].as_u64(), Some(cfg.rt.io_core as u64), "{report}");
    assert_ne!(cfg.rt.io_core, cfg.rt.controller_core);
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

#[test]
fn the_live_view_is_read_only_drops_foreign_samples_and_leaves_the_loop_alone() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "fox2", CFG);
    let pfx = prefix("fx2");
    let out = dir.path().join("run");
    let mut run = run_cmd(&cfg_path, &out, &pfx);
    run.args(["--foxglove", "127.0.0.1:0"]);
    let run = watch(run);
    let url = run.url();
    // A client that tries to write: advertise and publish, parameters, a service call.
    let tried = client_lines(client(&url, &["publish"]));
    // A stranger on the fin's state topic, under the plant's node name: its samples must not
    // be served (the controller does not take them either).
    let stranger = StateSample { seq: 999_999, k: 150, y_mm: 50.0, source_id: 1, ..Default::default() };
    let iox2 = Iox2 { dir: dir.path(), prefix: &pfx, node: Some("fin-plant-0") };
    let publisher = iox2.publish("fin/0/state", "finstack.StateSample.v1", &stranger, 400, 5);
    let lines = client_lines(client(&url, &["view", "1.5", "/fin/0/state,/fin/0/telemetry"]));
    finish_publisher(publisher, "iox2 service publish");
    run.finish("finstack run --foxglove");

    let tried = &tried[0];
    assert_eq!(tried["serverInfo"]["capabilities"], serde_json::json!([]), "{tried}");
    let statuses: Vec<String> =
        tried["statuses"].as_array().unwrap().iter().map(|s| s["message"].as_str().unwrap_or("").to_string()).collect();
    assert!(
        statuses.iter().any(|m| m.contains("clientPublish")),
        "the client's advertise was refused with an error status: {statuses:?}"
    );
    // nothing a client did reached the stack: run ≡ sim, no live change, no foreign command
    assert_eq!(
        std::fs::read(out.join("trajectory.csv")).unwrap(),
        sim_trajectory(&cfg_path, dir.path()),
        "run ≡ sim beside the live view, its clients and the stranger"
    );
    let summary = json(&out.join("summary.json"));
    assert!(summary.get("live_changes").is_none(), "{}", summary["live_changes"]);
    let logger = json(&out.join("logger.json"));
    for p in logger["topics"]["command"].as_array().unwrap() {
        // (`foreign` is written only when true)
        assert_ne!(p["foreign"], true, "only the controller commanded: {p}");
    }
    // the stranger's states were counted and dropped, never served
    let states = messages(&lines, "/fin/0/state");
    assert!(!states.is_empty(), "the plant's states were served");
    assert!(states.iter().all(|m| m["msg"]["seq"] != 999_999), "a stranger's state was served");
    assert_telemetry_is_the_trajectory(&messages(&lines, "/fin/0/telemetry"), &trajectory(&out.join("trajectory.csv")));
    let report = json(&out.join("foxglove.json"));
    let dropped = report["channels"]["/fin/0/state"]["foreign_dropped"].as_u64().unwrap();
    assert!(dropped > 0 && dropped <= 400, "{report}");
    assert_eq!(report["foreign_dropped"].as_u64(), Some(dropped), "{report}");
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
}

/// The local address of the TCP socket listening on `port`, from /proc/net/tcp{,6}.
fn listening_on(port: u16) -> Vec<String> {
    let mut found = Vec::new();
    for file in ["/proc/net/tcp", "/proc/net/tcp6"] {
        let text = std::fs::read_to_string(file).unwrap_or_default();
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            let (Some(local), Some(state)) = (f.get(1), f.get(3)) else { continue };
            let Some((addr, p)) = local.split_once(':') else { continue };
            if *state == "0A" && u16::from_str_radix(p, 16) == Ok(port) {
                found.push(addr.to_string());
            }
        }
    }
    found
}

#[test]
fn the_bind_address_defaults_to_localhost_and_a_bad_one_is_a_usage_error() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "fox3", "[loop]\nduration_s = 1.0\n");
    // the process without --ws-listen: 127.0.0.1:8765 (when that port is free here)
    if std::net::TcpListener::bind("127.0.0.1:8765").is_ok() && std::net::TcpListener::bind("0.0.0.0:8765").is_ok() {
        let pfx = prefix("fx3");
        let mut cmd = Command::new(bin("fin-foxglove"));
        cmd.args(["--ipc-prefix", &pfx, "--config"]).arg(&cfg_path).arg("--out").arg(dir.path().join("fox"));
        let p = watch(cmd);
        let url = p.url();
        assert_eq!(url, "ws://127.0.0.1:8765");
        assert_eq!(listening_on(8765), vec!["0100007F".to_string()], "bound to 127.0.0.1 only");
        signal(&p.guard.0, libc::SIGTERM);
        p.finish("fin-foxglove");
        let report = json(&dir.path().join("fox/foxglove.json"));
        assert_eq!(report["finished"], true, "{report}");
        let _ = finstack::wire::ipc::clean_up_domain(&pfx);
    } else {
        eprintln!("port 8765 is taken here: the default bind is checked by the --help text only");
    }
    // The SDK's server takes the protocol's new name only: a client that offers nothing but
    // `foxglove.websocket.v1` (older Lichtblick and Foxglove Studio builds) is refused with 400
    // (docs/foxglove.md says so; this notices when it changes).
    {
        let pfx = prefix("fx3l");
        let mut run = run_cmd(&cfg_path, &dir.path().join("legacy"), &pfx);
        run.args(["--foxglove", "127.0.0.1:0"]);
        let run = watch(run);
        let legacy = client_lines(client(&run.url(), &["legacy"]));
        run.finish("finstack run --foxglove");
        assert_eq!(legacy[0]["accepted"], false, "{}", legacy[0]);
        assert_eq!(legacy[0]["status"], 400, "{}", legacy[0]);
    }
    let help = finstack(&["foxglove", "--help"]).output().unwrap();
    assert!(String::from_utf8_lossy(&help.stdout).contains("[default: 127.0.0.1:8765]"));

    // a bad address: exit 2, one line naming the value and the rule
    let out = dir.path().join("bad");
    for (args, flag) in
        [(vec!["--foxglove", "localhost:8765"], "--foxglove"), (vec!["--foxglove", "127.0.0.1"], "--foxglove")]
    {
        let res = run_cmd(&cfg_path, &out, &prefix("fx3b")).args(&args).output().unwrap();
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(2), "{stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "one line: {stderr}");
        assert!(stderr.contains(flag) && stderr.contains(&format!("{:?}", args[1])) && stderr.contains("<ip>:<port>"));
    }
    let res = finstack(&["foxglove", "--connect", "tcp/127.0.0.1:7447", "--listen", "8765"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(2), "{stderr}");
    assert!(stderr.trim_end().lines().count() == 1 && stderr.contains("--listen") && stderr.contains("\"8765\""));
    // never on the controller's core: refused before anything starts
    let same = write_cfg(dir.path(), "fox3same", "[loop]\nduration_s = 1.0\n[rt]\nio_core = 1\ncontroller_core = 1\n");
    let res = run_cmd(&same, &out, &prefix("fx3c")).args(["--foxglove", "127.0.0.1:0"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("rt.io_core") && stderr.contains("controller"), "{stderr}");
    let res = finstack(&["foxglove"]).output().unwrap();
    assert_eq!(res.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&res.stderr).contains("--connect"));
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn finstack_foxglove_connect_serves_a_remote_stack_through_its_bridge() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), "fox4", CFG);
    let pfx = prefix("fx4");
    let out = dir.path().join("run");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut run = run_cmd(&cfg_path, &out, &pfx);
    run.args(["--bridge", &ep]);
    let mut run = Guard(run.stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap());
    let mut view = finstack(&["foxglove", "--connect", &ep, "--listen", "127.0.0.1:0", "--duration", "7"]);
    view.arg("--config").arg(&cfg_path);
    let view = watch(view);
    let url = view.url();
    let lines = client_lines(client(&url, &["view", "2.0", "/fin/0/telemetry,/fin/0/valve"]));
    assert!(wait_exit(&mut run.0, Duration::from_secs(60)).success(), "finstack run --bridge");
    view.finish("finstack foxglove --connect");

    let channels: BTreeSet<&str> =
        lines[0]["channels"].as_array().unwrap().iter().map(|c| c["topic"].as_str().unwrap()).collect();
    for t in ["state", "command", "valve", "telemetry", "params", "deadline_miss"] {
        assert!(channels.contains(format!("/fin/0/{t}").as_str()), "{t}: {channels:?}");
    }
    assert_eq!(lines[0]["serverInfo"]["capabilities"], serde_json::json!([]));
    assert_telemetry_is_the_trajectory(&messages(&lines, "/fin/0/telemetry"), &trajectory(&out.join("trajectory.csv")));
    assert!(!messages(&lines, "/fin/0/valve").is_empty(), "valve samples were served too");
}
