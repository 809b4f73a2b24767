//! The recording as the standard readers see it (issue 23): PyPI `mcap` with
//! `mcap-ros2-support` decodes every message of the default CDR recording field by field
//! equal to the samples published; JSON stays available; segments rotate by age with nothing
//! lost; the logger's drains do not allocate per message; foreign publishers are counted
//! apart.

use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::path::Path;
use std::time::Duration;

use finstack::config::Config;
use finstack::wire::ipc::Ipc;
use finstack::wire::samples::{
    CommandSample, ControlReply, ControlSample, ParamSample, ParamValue, StallSample, StateSample, TelemetrySample,
    ValveSample,
};

use crate::common::*;

/// Prints every message of one MCAP file as `[topic, {field: int | {"bits": u64}}]`, floats
/// by their IEEE bits, decoded by [`PY_DECODE`] (PyPI `mcap-ros2-support` for CDR).
const PY_FIELDS: &str = r#"
import json, struct, sys
from mcap.reader import make_reader
def plain(v):
    # floats by their bits; arrays and nested messages (a request's parameters) field by field
    if isinstance(v, float):
        return {"bits": struct.unpack("<Q", struct.pack("<d", v))[0]}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if hasattr(v, "__slots__"):
        return {k: plain(getattr(v, k)) for k in v.__slots__}
    return v
out = []
with open(sys.argv[1], "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
        fields = {k: plain(v) for k, v in decoded(schema, channel, message).items()}
        out.append([channel.topic, channel.message_encoding, schema.encoding, fields])
print(json.dumps(out))
"#;

/// Whether Python's decoded `fields` equal `sample` field by field: integers exactly, floats
/// bit for bit (a NaN as a NaN: JSON has none to compare its bits with), arrays and nested
/// messages element by element.
fn assert_fields_equal<T: serde::Serialize + Copy>(topic: &str, fields: &serde_json::Value, sample: &T) {
    // the JSON form keeps every finite f64 exactly (−0 included) and makes NaN null
    assert_value_equal(topic, fields, &serde_json::to_value(sample).unwrap());
}

fn assert_value_equal(path: &str, have: &serde_json::Value, want: &serde_json::Value) {
    use serde_json::Value;
    match (have, want) {
        (Value::Object(h), _) if h.contains_key("bits") => {
            let b = h["bits"].as_u64().unwrap();
            match want.as_f64() {
                Some(w) => assert_eq!(b, w.to_bits(), "{path}: {} ≠ {w}", f64::from_bits(b)),
                // JSON's null: the sample's float was not finite
                None => assert!(!f64::from_bits(b).is_finite(), "{path}: not finite, got {}", f64::from_bits(b)),
            }
        }
        (Value::Object(h), Value::Object(w)) => {
            assert_eq!(h.len(), w.len(), "{path}: the decoded fields are the sample's: {h:?}");
            for (name, want) in w {
                assert_value_equal(&format!("{path}.{name}"), &h[name], want);
            }
        }
        (Value::Array(h), Value::Array(w)) => {
            assert_eq!(h.len(), w.len(), "{path}: length");
            for (i, (h, w)) in h.iter().zip(w).enumerate() {
                assert_value_equal(&format!("{path}[{i}]"), h, w);
            }
        }
        _ => assert_eq!(have, want, "{path}"),
    }
}

/// Values that a lossy encoding would not keep: NaN, −0, a subnormal, the extremes.
fn special(i: u64) -> f64 {
    [f64::NAN, -0.0, 5e-324, f64::MAX, -1.0 / 3.0, 1e-300, std::f64::consts::PI][(i % 7) as usize] / (i as f64 + 1.0)
}

fn stop(mut p: Guard, what: &str) -> String {
    signal(&p.0, libc::SIGTERM);
    let status = wait_exit(&mut p.0, Duration::from_secs(30));
    let mut err = String::new();
    if let Some(e) = p.0.stderr.as_mut() {
        std::io::Read::read_to_string(e, &mut err).unwrap();
    }
    assert!(status.success(), "{what} exits cleanly: {status:?} {err}");
    err
}

/// Samples of every recorded type, published into a real `fin-logger`, are decoded by PyPI
/// `mcap` + `mcap-ros2-support` from the default (CDR) recording equal to the samples in
/// memory, field by field, bit for bit; the publisher is not the fin's controller, valve
/// driver, plant or sentinel, so every entry of `logger.json` is foreign.
#[test]
fn pypi_mcap_ros2_decodes_every_recorded_sample_equal_to_the_one_published() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "fields", "");
    let config = Config::load(Some(&cfg)).unwrap();
    let core = config.rt.stack_cores()[0];
    let (out, pfx) = (dir.path().join("rec"), prefix("fld"));
    let args = [
        OsStr::new("--config"),
        cfg.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
        OsStr::new("--ipc-prefix"),
        OsStr::new(&pfx),
    ];
    let logger = start_logger(&args);
    let ipc = Ipc::open(&pfx, "recording-test", config.fin.id).unwrap();
    let state = ipc.publisher_at::<StateSample>(config.fin.id).unwrap();
    let command = ipc.publisher_at::<CommandSample>(config.fin.id).unwrap();
    let valve = ipc.publisher_at::<ValveSample>(config.fin.id).unwrap();
    let telemetry = ipc.publisher_at::<TelemetrySample>(config.fin.id).unwrap();
    let params = ipc.publisher_at::<ParamSample>(config.fin.id).unwrap();
    let stall = ipc.publisher_at::<StallSample>(core as u32).unwrap();
    let control = ipc.publisher_at::<ControlSample>(config.fin.id).unwrap();
    let control_reply = ipc.publisher_at::<ControlReply>(config.fin.id).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let n = 40u64;
    let mut published = BTreeMap::<String, Vec<Box<dyn Fn(&serde_json::Value)>>>::new();
    for i in 0..n {
        let s = StateSample {
            seq: i,
            k: u64::MAX - i,
            sample_time_ns: 1_000_000_007 * i,
            t_s: special(i),
            y_mm: special(i + 1),
            z_mm: f64::NAN,
            u_eff_v: special(i + 2),
            source_id: u32::MAX,
            flags: i as u32,
        };
        state.publish(s).unwrap();
        let c =
            CommandSample { seq: i, k: i, u_v: special(i + 3), source_id: 7, flags: 0xFFFF_0000, ..Default::default() };
        command.publish(c).unwrap();
        let v =
            ValveSample { seq: i, lower_v: special(i + 4), upper_v: -special(i), applied_ns: i, ..Default::default() };
        valve.publish(v).unwrap();
        let t = TelemetrySample {
            seq: i,
            k: i,
            z_d_mm: special(i + 5),
            y_mm: special(i + 6),
            z2_hat: -special(i + 1),
            misses: i * 3,
            reserved: 0,
            ..Default::default()
        };
        telemetry.publish(t).unwrap();
        let p =
            ParamSample { seq: i, param: (i % 9) as u32, from: special(i), to: special(i + 2), ..Default::default() };
        params.publish(p).unwrap();
        let st = StallSample {
            seq: i,
            release_ns: i << 40,
            late_ns: 200_000 + i,
            prev_wake_ns: (i << 40).saturating_sub(250_000 + i),
            core: core as u32,
            source_id: core as u32,
        };
        stall.publish(st).unwrap();
        let mut cs = ControlSample { seq: i, request_id: u64::MAX - i, issued_ns: i, command: 2, ..Default::default() };
        cs.n_params = (i % 4) as u32;
        for (j, p) in cs.params.iter_mut().enumerate() {
            *p = ParamValue { param: j as u32 + 1, reserved: 0, value: special(i + j as u64) };
        }
        control.publish(cs).unwrap();
        let cr = ControlReply {
            seq: i,
            request_id: u64::MAX - i,
            k: i,
            age_ns: u64::MAX,
            answered_ns: i,
            status: 3,
            ..Default::default()
        };
        control_reply.publish(cr).unwrap();
        for (topic, check) in [
            ("state", Box::new(move |f: &serde_json::Value| assert_fields_equal("state", f, &s)) as Box<dyn Fn(&_)>),
            ("command", Box::new(move |f: &serde_json::Value| assert_fields_equal("command", f, &c))),
            ("valve", Box::new(move |f: &serde_json::Value| assert_fields_equal("valve", f, &v))),
            ("telemetry", Box::new(move |f: &serde_json::Value| assert_fields_equal("telemetry", f, &t))),
            ("params", Box::new(move |f: &serde_json::Value| assert_fields_equal("params", f, &p))),
            ("stall", Box::new(move |f: &serde_json::Value| assert_fields_equal("stall", f, &st))),
            ("control", Box::new(move |f: &serde_json::Value| assert_fields_equal("control", f, &cs))),
            ("control_reply", Box::new(move |f: &serde_json::Value| assert_fields_equal("control_reply", f, &cr))),
        ] {
            published.entry(topic.to_string()).or_default().push(check);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(400));
    stop(logger, "fin-logger");
    let decoded = run_python(PY_FIELDS, &[&out.join("recording.mcap")]);
    let mut seen = BTreeMap::<String, usize>::new();
    for m in decoded.as_array().unwrap() {
        let (channel, encoding, schema_encoding, fields) = (m[0].as_str().unwrap(), &m[1], &m[2], &m[3]);
        assert_eq!((encoding.as_str(), schema_encoding.as_str()), (Some("cdr"), Some("ros2msg")), "{channel}");
        let topic = channel.rsplit('/').next().unwrap();
        if topic == "steal" {
            continue; // the logger's own samples of /proc/stat
        }
        let i = seen.entry(topic.to_string()).or_default();
        published[topic][*i](fields);
        *i += 1;
    }
    for topic in ["state", "command", "valve", "telemetry", "params", "stall", "control", "control_reply"] {
        assert_eq!(seen.get(topic).copied(), Some(n as usize), "{topic}: every sample published is in the file");
    }
    let report = json(&out.join("logger.json"));
    for (topic, entries) in report["topics"].as_object().unwrap() {
        if topic != "steal" {
            assert!(entries.as_array().unwrap().iter().all(|c| c["foreign"] == true), "{topic}: {entries}");
        }
    }
    let _ = finstack::wire::ipc::remove_unused_domain(&pfx);
}

/// A run of the real stack at 1 kHz in the default encoding: PyPI `mcap-ros2-support` decodes
/// every telemetry sample equal to trajectory.csv's row of its cycle (the same in-memory
/// sample, written by the logger as text), and every topic's count is `logger.json`'s. The
/// logger's drains allocate nothing per message: what they allocate apart from new
/// publishers' look-ups is a few calls per chunk (one chunk per checkpoint).
#[test]
fn a_1khz_run_reads_back_in_pypi_equal_to_its_trajectory_and_the_logger_allocates_per_chunk_only() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    // 6 s: the drains allocate ~300 times once, at the start (not split by cause; the first
    // receives connect the subscriptions), which in 3 s of 1 kHz came within 2 % of one per
    // 20 messages; each further 3 s adds ~170 (~14 per chunk)
    let cfg = write_cfg(dir.path(), "khz", "[loop]\nperiod_s = 0.001\nduration_s = 6.0\n");
    let config = Config::load(Some(&cfg)).unwrap();
    let out = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg, &out, &prefix("khz")));
    let decoded = run_python(PY_FIELDS, &[&out.join("recording.mcap")]);
    let rows: Vec<Vec<String>> = std::fs::read_to_string(out.join("trajectory.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    assert_eq!(rows.len() as u64, config.loop_.cycles());
    let header: Vec<String> = finstack::data::trajectory::TRAJECTORY_HEADER.split(',').map(str::to_string).collect();
    let mut per_topic = BTreeMap::<String, u64>::new();
    let mut telemetry = 0;
    for m in decoded.as_array().unwrap() {
        let topic = m[0].as_str().unwrap().rsplit('/').next().unwrap().to_string();
        *per_topic.entry(topic.clone()).or_default() += 1;
        if topic != "telemetry" {
            continue;
        }
        let fields = &m[3];
        let k = fields["k"].as_u64().unwrap() as usize;
        for (col, text) in header.iter().zip(&rows[k]).skip(1) {
            let want: f64 = text.parse().unwrap();
            let got =
                f64::from_bits(fields[col.as_str()]["bits"].as_u64().unwrap_or_else(|| panic!("{col}: {fields}")));
            assert!(got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()), "k {k} {col}: {got} ≠ {want}");
        }
        telemetry += 1;
    }
    assert_eq!(telemetry, config.loop_.cycles());
    let report = json(&out.join("logger.json"));
    assert_eq!(report["encoding"], "cdr");
    let recorded: BTreeMap<String, u64> = report["topics"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(t, v)| (t.clone(), v.as_array().unwrap().iter().map(|c| c["recorded"].as_u64().unwrap()).sum()))
        .collect();
    assert_eq!(per_topic, recorded, "PyPI reads what logger.json says the file holds");
    let d = &report["drain"];
    let (messages, system, pool, new_publishers) = (
        d["messages"].as_u64().unwrap(),
        d["system_allocations"].as_u64().unwrap(),
        d["pool_allocations"].as_u64().unwrap(),
        d["new_publisher_allocations"].as_u64().unwrap(),
    );
    assert!(messages >= 4 * config.loop_.cycles(), "{d}");
    let per_chunk = system + pool - new_publishers;
    // one chunk per checkpoint (250 ms), with the run's start and end around it
    let chunks = (config.loop_.duration_s / 0.25).ceil() as u64 + 20;
    assert!(per_chunk <= 64 * chunks, "{per_chunk} allocations over {chunks} chunks: {d}");
    assert!(per_chunk * 20 < messages, "not one per message: {per_chunk} over {messages} messages: {d}");
}

/// `[recording] encoding = "json"`: JSON messages with JSON schemas, which PyPI `mcap` reads
/// as JSON, and `logger.json` says so.
#[test]
fn json_recording_on_request() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "json", "[loop]\nduration_s = 1.0\n[recording]\nencoding = \"json\"\n");
    let out = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg, &out, &prefix("jsn")));
    let decoded = run_python(PY_FIELDS, &[&out.join("recording.mcap")]);
    let msgs = decoded.as_array().unwrap();
    assert!(!msgs.is_empty());
    assert!(msgs.iter().all(|m| m[1] == "json" && m[2] == "jsonschema"), "{}", msgs[0]);
    assert_eq!(json(&out.join("logger.json"))["encoding"], "json");
    // the Rust readers read it too: one telemetry row per cycle
    let config = Config::load(Some(&cfg)).unwrap();
    let n = mcap_messages(&out.join("recording.mcap")).iter().filter(|(t, _)| t == "telemetry").count();
    assert_eq!(n as u64, config.loop_.cycles());
}

/// `[recording] segment_s`: the logger finishes a segment every `segment_s` and goes on in
/// the next; each segment is a finished MCAP with a summary that PyPI `mcap` opens, the
/// segments hold every sample once (no gap, no repeat), the trajectory is whole, and the
/// summary counts nothing lost.
#[test]
fn segments_rotate_by_age_with_nothing_lost() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_cfg(dir.path(), "rot", "[loop]\nduration_s = 4.5\n[recording]\nsegment_s = 1.0\n");
    let config = Config::load(Some(&cfg)).unwrap();
    let out = dir.path().join("run");
    run_ok(&mut run_cmd(&cfg, &out, &prefix("rot")));
    let files = finstack::data::recording::recording_segments(&out);
    // the run's processes start before the loop and stop after it: a segment or two more
    let expected = (config.loop_.duration_s / config.recording.segment_s) as usize;
    assert!(files.len() >= expected && files.len() <= expected + 3, "{} segments: {files:?}", files.len());
    let paths: Vec<&Path> = files.iter().map(|p| p.as_path()).collect();
    let read = run_python(PY_MCAP, &paths);
    let mut telemetry_seqs = Vec::new();
    for (n, f) in files.iter().enumerate() {
        let entry = &read[f.to_str().unwrap()];
        assert_eq!(entry["summary"], true, "{}: a finished MCAP with its summary", f.display());
        let report = json(&out.join(finstack::data::recording::segment_file("logger", "json", n as u32)));
        assert_eq!(report["finished"], true);
        assert_eq!(report["rotated"] == true, n + 1 < files.len(), "segment {n}: {report}");
        if let Some(list) = entry["messages"]["telemetry"].as_array() {
            telemetry_seqs.extend(list.iter().map(|p| p[1].as_u64().unwrap()));
        }
    }
    let cycles = config.loop_.cycles();
    assert_eq!(telemetry_seqs, (0..cycles).collect::<Vec<_>>(), "every cycle once, in order, across the segments");
    let summary = json(&out.join("summary.json"));
    let lost: u64 = summary["faults"]["lost_samples"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(lost, 0, "{}", summary["faults"]);
    assert_eq!(summary["faults"]["logger_segments"].as_u64().unwrap() as usize, files.len());
    assert!(summary["faults"]["recording_gaps"].as_array().unwrap().is_empty());
    let rows = std::fs::read_to_string(out.join("trajectory.csv")).unwrap().lines().count() - 1;
    assert!(rows > 0 && (rows as u64) < cycles, "the first segment's trajectory holds only its own rows");
    assert_replays_exactly(&out);
}
