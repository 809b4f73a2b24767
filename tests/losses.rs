//! Every loss counted: for every producer and topic, restarted or not, the summary's
//! `recorded + lost = sent`, and its `sent` is what an independent witness saw.
//!
//! The witness is this test's own iceoryx2 subscriber, connected before the stack starts and
//! drained every 2 ms until after it stops: it counts each publisher's samples and checks
//! they run 0, 1, 2, … without a hole, so its count is what that publisher sent — a SIGKILLed
//! one's included. The sentinels' reports give the stall samples they published. The
//! logger is killed early and never restarted, so most of what follows is lost, and the
//! summary has to count it from the publishers' own tallies.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use finstack::data::summary::FaultSection;
use finstack::wire::ipc::{Ipc, TopicSubscriber};
use finstack::wire::recording::Recordable;
use finstack::wire::samples::{
    CommandSample, ControlReply, ControlSample, StallSample, StateSample, TelemetrySample, ValveSample,
};
use finstack::RunSummary;

use crate::common::*;

/// What the witness saw of one publisher.
#[derive(Debug, Default, Clone, Copy)]
struct Seen {
    count: u64,
    first: u64,
    last: u64,
    /// Every sample's seq was the previous one's plus one.
    contiguous: bool,
}

/// (topic, publisher) → what was seen.
type Sightings = BTreeMap<(String, String), Seen>;

struct Witness {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Sightings>,
}

fn take<T: Recordable>(sub: &TopicSubscriber<T>, seen: &mut Sightings) {
    sub.drain_with_origin(|p, s: T| {
        let e = seen.entry((T::TOPIC.to_string(), p.to_string())).or_insert(Seen {
            first: s.seq(),
            contiguous: true,
            ..Seen::default()
        });
        if e.count > 0 && s.seq() != e.last + 1 {
            e.contiguous = false;
        }
        e.last = s.seq();
        e.count += 1;
    })
    .unwrap();
}

/// Subscribes to fin 0's topics and the host topics of `cores` under `pfx`, and returns once
/// every subscription exists.
fn witness(pfx: &str, cores: Vec<usize>) -> Witness {
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let pfx = pfx.to_string();
    let halt = Arc::clone(&stop);
    let thread = std::thread::spawn(move || {
        let ipc = Ipc::open(&pfx, "loss-witness", 0).unwrap();
        let n = finstack::wire::ipc::MAX_SUBSCRIBER_BUFFER;
        let state = ipc.quiet_subscriber_at::<StateSample>(0, n).unwrap();
        let command = ipc.quiet_subscriber_at::<CommandSample>(0, n).unwrap();
        let valve = ipc.quiet_subscriber_at::<ValveSample>(0, n).unwrap();
        let telemetry = ipc.quiet_subscriber_at::<TelemetrySample>(0, n).unwrap();
        let control = ipc.quiet_subscriber_at::<ControlSample>(0, n).unwrap();
        let reply = ipc.quiet_subscriber_at::<ControlReply>(0, n).unwrap();
        let stalls: Vec<_> =
            cores.iter().map(|&c| ipc.quiet_subscriber_at::<StallSample>(c as u32, n).unwrap()).collect();
        ready_tx.send(()).unwrap();
        let mut seen = Sightings::new();
        loop {
            let last = halt.load(Ordering::Relaxed);
            take(&state, &mut seen);
            take(&command, &mut seen);
            take(&valve, &mut seen);
            take(&telemetry, &mut seen);
            take(&control, &mut seen);
            take(&reply, &mut seen);
            for s in &stalls {
                take(s, &mut seen);
            }
            if last {
                return seen;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    });
    ready_rx.recv_timeout(Duration::from_secs(10)).expect("the witness subscribed");
    Witness { stop, thread }
}

impl Witness {
    /// Stops watching (after the stack stopped) and removes what the witness left of the
    /// prefix: per topic, the samples each publisher sent.
    fn finish(self, pfx: &str) -> (Sightings, BTreeMap<String, u64>) {
        self.stop.store(true, Ordering::Relaxed);
        let seen = self.thread.join().unwrap();
        finstack::wire::ipc::clean_up_domain(pfx).unwrap();
        let mut per_topic = BTreeMap::new();
        for ((topic, publisher), s) in &seen {
            assert!(s.contiguous && s.first == 0, "{topic} {publisher}: the witness saw every sample from 0: {s:?}");
            *per_topic.entry(topic.clone()).or_default() += s.count;
        }
        (seen, per_topic)
    }
}

/// A 4 s run of the embedded default in a temporary folder, its prefix, and a witness on it.
struct Setup {
    _dir: tempfile::TempDir,
    cfg_path: std::path::PathBuf,
    cfg: finstack::Config,
    pfx: String,
    out: std::path::PathBuf,
    witness: Witness,
}

fn setup(name: &str, tag: &str) -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = write_cfg(dir.path(), name, "[loop]\nduration_s = 4.0\n");
    let cfg = finstack::Config::load(Some(&cfg_path)).unwrap();
    let pfx = prefix(tag);
    let out = dir.path().join("run");
    let witness = witness(&pfx, cfg.rt.stack_cores());
    Setup { _dir: dir, cfg_path, cfg, pfx, out, witness }
}

fn faults_of(dir: &Path) -> FaultSection {
    RunSummary::read(&dir.join("summary.json")).unwrap().faults.expect("a run has a faults section")
}

/// For every topic anyone sent on: recorded + lost = sent, and sent is what the witness saw.
fn assert_every_loss_counted(f: &FaultSection, witnessed: &BTreeMap<String, u64>) {
    for (topic, &sent) in witnessed {
        let recorded = f.recorded_samples.get(topic).copied().unwrap_or(0);
        let lost = f.lost_samples.get(topic).copied().unwrap_or(0);
        assert_eq!(f.sent_samples.get(topic).copied(), Some(sent), "{topic}: the summary's sent is the witness's");
        assert_eq!(recorded + lost, sent, "{topic}: recorded {recorded} + lost {lost} = sent {sent}");
    }
    assert_eq!(f.uncounted_publishers, 0);
}

#[test]
fn a_restarted_producer_and_the_sentinels_stalls_are_counted_after_the_last_logger_died() {
    let _g = serial();
    let Setup { _dir, cfg_path, cfg, pfx, out, witness: w } = setup("losses", "loss");
    // the logger dies first and stays dead; then the plant and the valve driver are killed and
    // restarted, and a FIFO 99 hog stalls the controller's core so that its sentinel publishes
    let hog = format!("hog:core{}@2.6+30ms:fifo99", cfg.rt.controller_core);
    let faults =
        ["kill:logger@1.0", "kill:plant@1.4", "restart:plant@1.8", "kill:valve@2.0", "restart:valve@2.3", &hog];
    let mut cmd = run_cmd(&cfg_path, &out, &pfx);
    for f in faults {
        cmd.args(["--fault", f]);
    }
    run_ok(&mut cmd);
    let (seen, witnessed) = w.finish(&pfx);
    let f = faults_of(&out);
    assert_every_loss_counted(&f, &witnessed);
    for topic in ["state", "valve"] {
        let publishers = seen.keys().filter(|(t, _)| t == topic).count();
        assert!(publishers >= 2, "{topic}: the restart made a second publisher ({publishers})");
        assert!(f.unrecorded_tail.get(topic).copied().unwrap_or(0) > 0, "{topic}: the dead logger lost its tail");
    }
    // the stall samples: what the sentinels themselves say they published
    let stalls: u64 = cfg
        .rt
        .stack_cores()
        .iter()
        .map(|c| json(&out.join(format!("sentinel-{c}.json")))["stalls"].as_array().unwrap().len() as u64)
        .sum();
    assert!(stalls > 0, "the hog stalled a sentinel");
    assert_eq!(witnessed.get("stall").copied(), Some(stalls), "every stall published was seen");
    assert!(f.lost_samples.get("stall").copied().unwrap_or(0) > 0, "the hog's stall came after the logger died");
    // the tallies are in the run directory, and none is left in tmpfs
    assert!(out.join("tally.json").is_file());
    assert!(!finstack::wire::tally::dir_for(&pfx).exists());
}

#[test]
fn operator_requests_and_answers_are_recorded_and_read_back_with_their_parameters() {
    let _g = serial();
    let Setup { _dir, cfg_path, cfg: _, pfx, out, witness: w } = setup("controls", "ctl");
    let mut stack = Guard(run_cmd(&cfg_path, &out, &pfx).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap());
    wait_for_file(&out.join("trajectory.csv"), 2000, Duration::from_secs(30));
    let set = finstack(&["set", "--ipc-prefix", &pfx, "--timeout-ms", "10000", "--config"])
        .arg(&cfg_path)
        .args(["controller.k=65", "controller.b0=7000"])
        .output()
        .unwrap();
    assert!(set.status.success(), "set: {}", String::from_utf8_lossy(&set.stderr));
    assert!(wait_exit(&mut stack.0, Duration::from_secs(60)).success());
    let (_, witnessed) = w.finish(&pfx);
    let f = faults_of(&out);
    assert_every_loss_counted(&f, &witnessed);
    for topic in ["control", "control_reply"] {
        let sent = witnessed.get(topic).copied().unwrap_or(0);
        assert!(sent >= 1, "{topic}: the set was sent and answered");
        assert_eq!(f.recorded_samples.get(topic).copied(), Some(sent), "{topic}: a live logger recorded all of it");
    }
    // PyPI mcap with mcap-ros2-support decodes the request with its nested parameters
    let v = run_python(PY_CONTROL, &[&out.join("recording.mcap")]);
    let requests = v["control"].as_array().unwrap();
    assert_eq!(requests.len() as u64, witnessed["control"]);
    let r = &requests[0];
    assert_eq!(r["n_params"], 2, "{r}");
    let k = finstack::model::live::LiveParam::from_key("controller.k").unwrap().code();
    let b0 = finstack::model::live::LiveParam::from_key("controller.b0").unwrap().code();
    let mut got: Vec<(u64, f64)> =
        r["params"].as_array().unwrap()[..2].iter().map(|p| (p[0].as_u64().unwrap(), p[1].as_f64().unwrap())).collect();
    got.sort_by_key(|p| p.0);
    let mut want = vec![(u64::from(k), 65.0), (u64::from(b0), 7000.0)];
    want.sort_by_key(|p| p.0);
    assert_eq!(got, want);
    let answers = v["control_reply"].as_array().unwrap();
    assert!(answers.iter().any(|a| a["request_id"] == r["request_id"]), "the answer to the request is recorded");
}

/// PyPI `mcap` + `mcap-ros2-support`: the `control` requests (`n_params`, `request_id`,
/// `params` as [code, value] pairs) and the `control_reply` answers (`request_id`).
const PY_CONTROL: &str = r#"
import json, sys
from mcap.reader import make_reader
out = {"control": [], "control_reply": []}
with open(sys.argv[1], "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages():
        topic = channel.topic.rsplit("/", 1)[-1]
        if topic == "control":
            v = decoded(schema, channel, message)
            params = [[p.param, p.value] for p in v["params"]]
            out["control"].append({"n_params": v["n_params"], "request_id": v["request_id"], "params": params})
        elif topic == "control_reply":
            out["control_reply"].append({"request_id": decoded(schema, channel, message)["request_id"]})
print(json.dumps(out))
"#;
