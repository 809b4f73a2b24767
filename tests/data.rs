//! Data that survives faults, read back with independent standard tools: the PyPI `mcap`
//! reader for every recording segment (after the logger was SIGKILLed, restarted, or ran out
//! of disk) and the PyPI `hdrhistogram` decoder for every `.hist` file. Expected counts come
//! from the config (cycles) and the producers' own reports, never from literals.

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use finstack::config::Config;
use finstack::data::summary::FaultSection;
use finstack::RunSummary;

use crate::common::*;

fn faults_of(dir: &Path) -> FaultSection {
    let s = RunSummary::read(&dir.join("summary.json")).unwrap();
    s.faults.expect("a run has a faults section")
}

/// paper-sine shortened to `duration_s`; returns the file and the loaded config.
fn sine_cfg(dir: &Path, name: &str, duration_s: f64) -> (PathBuf, Config) {
    let text = std::fs::read_to_string(config("paper-sine.toml"))
        .unwrap()
        .replace("name = \"paper-sine\"", &format!("name = \"{name}\""))
        .replace("duration_s = 10.0", &format!("duration_s = {duration_s:?}"));
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    let cfg = Config::load(Some(&p)).unwrap();
    assert_eq!(cfg.loop_.duration_s, duration_s, "the test's config edit took");
    (p, cfg)
}

fn os(v: &[std::ffi::OsString]) -> Vec<&OsStr> {
    v.iter().map(|s| s.as_os_str()).collect()
}

fn run_stack(cfg: &Path, out: &Path, pfx: &str, faults: &[&str]) {
    let mut cmd = finstack(&["run", "--quiet", "--no-report", "--ipc-prefix", pfx, "--config"]);
    cmd.arg(cfg).arg("--out").arg(out);
    for f in faults {
        cmd.args(["--fault", f]);
    }
    run_ok(&mut cmd);
}

fn segments(dir: &Path) -> Vec<PathBuf> {
    let s = finstack::data::recording::recording_segments(dir);
    assert!(!s.is_empty(), "no recording in {}", dir.display());
    s
}

/// Per segment file: topic → (source_id, seq) as PyPI `mcap` reads them.
fn read_with_pypi_mcap(files: &[PathBuf]) -> BTreeMap<PathBuf, BTreeMap<String, Vec<(u64, u64)>>> {
    let paths: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
    let v = run_python(PY_MCAP, &paths);
    files
        .iter()
        .map(|f| {
            let entry = &v[f.to_str().unwrap()];
            let msgs = entry["messages"].as_object().unwrap_or_else(|| panic!("{}: {entry}", f.display()));
            let topics = msgs
                .iter()
                .map(|(t, list)| {
                    let pairs = list
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|p| (p[0].as_u64().unwrap(), p[1].as_u64().unwrap()))
                        .collect();
                    (t.clone(), pairs)
                })
                .collect();
            (f.clone(), topics)
        })
        .collect()
}

/// The samples each producer sent, from the config and the producers' reports: one command
/// and one telemetry per cycle, a state for k = 0 plus one per valve sample (lockstep), and
/// the valve driver's applied, watchdog and shutdown-vent samples.
fn sent(cfg: &Config, out: &Path) -> BTreeMap<&'static str, u64> {
    let cycles = cfg.loop_.cycles();
    let controller = json(&out.join("controller.json"));
    assert_eq!(controller["counters"]["cycles"].as_u64(), Some(cycles), "every cycle ran");
    // each lockstep stall sends one hold command besides the cycles' commands
    let commands = cycles + controller["counters"]["lockstep_stalls"].as_u64().unwrap();
    let valve = json(&out.join("valve.json"));
    let vsent = valve["counters"]["applied"].as_u64().unwrap()
        + valve["counters"]["watchdog_vent_samples"].as_u64().unwrap()
        + 1;
    BTreeMap::from([("command", commands), ("telemetry", cycles), ("state", cycles + 1), ("valve", vsent)])
}

/// Recorded per topic in one segment's `logger.json`.
fn report_recorded(report: &serde_json::Value) -> BTreeMap<String, u64> {
    report["topics"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(t, v)| (t.clone(), v.as_array().unwrap().iter().map(|c| c["recorded"].as_u64().unwrap()).sum()))
        .collect()
}

fn count(topics: &BTreeMap<String, Vec<(u64, u64)>>) -> BTreeMap<String, u64> {
    topics.iter().map(|(t, v)| (t.clone(), v.len() as u64)).collect()
}

#[test]
fn hist_files_decode_with_pypi_hdrhistogram_and_match_the_summary() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (cfg, _) = sine_cfg(dir.path(), "hist", 1.5);
    let out = dir.path().join("run");
    run_stack(&cfg, &out, &prefix("hi"), &[]);
    let summary = RunSummary::read(&out.join("summary.json")).unwrap();
    let latency = summary.latency_ns.expect("a run has latency figures");
    let measures = ["wake", "compute", "response", "actuation", "state_age"];
    let files: Vec<PathBuf> = measures.iter().map(|m| out.join(format!("{m}.hist"))).collect();
    let decoded = run_python(PY_HIST, &files.iter().map(PathBuf::as_path).collect::<Vec<_>>());
    for (m, f) in measures.iter().zip(&files) {
        let d = &decoded[f.to_str().unwrap()];
        assert_eq!(d["count"].as_u64(), Some(latency[*m].count), "{m}: count");
        assert_eq!(d["max"].as_u64(), Some(latency[*m].max), "{m}: max");
        assert!(latency[*m].count > 0, "{m}: something was measured");
        // our own reader agrees with the independent one
        let ours = finstack::rt::latency::read_hist_file(f).unwrap().figures();
        assert_eq!((ours.count, ours.max), (d["count"].as_u64().unwrap(), d["max"].as_u64().unwrap()));
    }
}

#[test]
fn every_segment_opens_with_pypi_mcap_after_a_sigkill_and_restart_and_recorded_plus_lost_is_sent() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (cfg_path, cfg) = sine_cfg(dir.path(), "killrestart", 4.0);
    let out = dir.path().join("run");
    run_stack(&cfg_path, &out, &prefix("kr"), &["kill:logger@1.3", "restart:logger@2.1"]);
    let files = segments(&out);
    assert_eq!(files.len(), 2, "the kill and the restart make two segments");
    let read = read_with_pypi_mcap(&files);
    // each segment holds exactly what its logger reported
    for (n, f) in files.iter().enumerate() {
        let report = json(&out.join(finstack::data::recording::segment_file("logger", "json", n as u32)));
        assert_eq!(count(&read[f]), report_recorded(&report), "{}: file vs its logger report", f.display());
    }
    // distinct samples over all segments (a restarted logger is handed each topic's last
    // sample again) plus the counted loss is what was sent
    let faults = faults_of(&out);
    for (topic, sent) in sent(&cfg, &out) {
        let distinct: BTreeSet<(u64, u64)> =
            read.values().flat_map(|t| t.get(topic).into_iter().flatten().copied()).collect();
        let lost = faults.lost_samples.get(topic).copied().unwrap_or(0);
        assert_eq!(distinct.len() as u64 + lost, sent, "{topic}: recorded {} + lost {lost} = sent", distinct.len());
        assert_eq!(faults.recorded_samples[topic], distinct.len() as u64, "{topic}: the summary counts the files");
        assert!(lost > 0, "{topic}: the kill lost samples (else this test proves nothing)");
    }
    // finstack report and export read every segment
    run_ok(finstack(&["export"]).arg(&out).arg("--csv"));
    let rows = std::fs::read_to_string(out.join("telemetry.csv")).unwrap().lines().count() as u64 - 1;
    let all_tel: u64 = read.values().map(|t| t["telemetry"].len() as u64).sum();
    assert_eq!(rows, all_tel, "export holds the telemetry of both segments");
}

#[test]
fn a_sigkilled_logger_without_restart_leaves_a_segment_pypi_mcap_opens() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (cfg_path, cfg) = sine_cfg(dir.path(), "killonly", 2.5);
    let out = dir.path().join("run");
    run_stack(&cfg_path, &out, &prefix("ko"), &["kill:logger@1.4"]);
    let files = segments(&out);
    assert_eq!(files.len(), 1);
    let bytes = std::fs::read(&files[0]).unwrap();
    let read = read_with_pypi_mcap(&files);
    let report = json(&out.join("logger.json"));
    let recorded = report_recorded(&report);
    assert_eq!(count(&read[&files[0]]), recorded, "the killed segment holds what its report says");
    // the segment holds the cycles from the first on, without a hole
    let tel: Vec<u64> = read[&files[0]]["telemetry"].iter().map(|p| p.1).collect();
    assert!(!tel.is_empty());
    assert_eq!(tel, (0..tel.len() as u64).collect::<Vec<_>>(), "telemetry 0..n, contiguous");
    assert!((tel.len() as u64) < cfg.loop_.cycles(), "the kill ended the recording early");
    assert!(finstack::data::recording::is_finished_mcap(&bytes), "ends in a footer");
    // what the producers sent after the logger's last checkpoint is counted as lost
    let f = faults_of(&out);
    assert!(!f.unrecorded_tail.is_empty(), "the tail after the last checkpoint is counted");
    for (topic, sent) in sent(&cfg, &out) {
        let (recorded, lost) = (f.recorded_samples.get(topic).copied().unwrap_or(0), f.lost_samples[topic]);
        assert_eq!(recorded + lost, sent, "{topic}: recorded {recorded} + lost {lost} = sent");
        assert!(f.unrecorded_tail[topic] <= lost, "{topic}: the tail is part of the loss");
    }
}

/// A tmpfs mounted for the test, unmounted when dropped.
struct Tmpfs(PathBuf);

/// A 120 KiB tmpfs at `dir/small` (the test needs root): a disk that fills within seconds.
fn small_tmpfs(dir: &Path) -> (PathBuf, Tmpfs) {
    let mnt = dir.join("small");
    std::fs::create_dir(&mnt).unwrap();
    let ok = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=120k", "tmpfs"])
        .arg(&mnt)
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "mount -t tmpfs failed (the test needs root)");
    (mnt.clone(), Tmpfs(mnt))
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_never_stops_the_stack_and_what_was_written_stays_readable() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (mnt, _mounted) = small_tmpfs(dir.path());
    // ~14 KiB/s of compressed recording plus ~13 KiB/s of trajectory.csv at 100 Hz: 120 KiB
    // is full within 5 s of the 8
    let (cfg_path, cfg) = sine_cfg(dir.path(), "diskfull", 8.0);
    let pfx = prefix("df");
    let rest = dir.path().join("rest");
    let args = |out: &Path| -> Vec<std::ffi::OsString> {
        [
            "--config".into(),
            cfg_path.clone().into_os_string(),
            "--out".into(),
            out.as_os_str().to_owned(),
            "--ipc-prefix".into(),
            pfx.clone().into(),
        ]
        .to_vec()
    };
    let largs = args(&mnt);
    let rargs = args(&rest);
    let logger = start_logger(&os(&largs));
    let plant = start_process("fin-plant", &os(&rargs));
    let valve = start_process("fin-valve", &os(&rargs));
    let mut controller =
        std::process::Command::new(bin("fin-controller")).args(os(&rargs)).stdout(Stdio::null()).spawn().unwrap();
    assert!(wait_exit(&mut controller, Duration::from_secs(60)).success(), "the controller ran to the end");
    for (name, mut p) in [("fin-valve", valve), ("fin-plant", plant), ("fin-logger", logger)] {
        signal(&p.0, libc::SIGTERM);
        let status = wait_exit(&mut p.0, Duration::from_secs(20));
        let mut err = String::new();
        if let Some(e) = p.0.stderr.as_mut() {
            std::io::Read::read_to_string(e, &mut err).unwrap();
        }
        assert!(status.success(), "{name} exits cleanly: {status:?} {err}");
        if name == "fin-logger" {
            let lines: Vec<&str> = err.lines().filter(|l| l.contains("recording.mcap")).collect();
            assert_eq!(lines.len(), 1, "one line about the recording: {err}");
            assert!(lines[0].contains("No space left") && lines[0].contains(mnt.to_str().unwrap()), "{err}");
        }
    }
    let _ = finstack::wire::ipc::remove_unused_domain(&pfx);
    let report = json(&mnt.join("logger.json"));
    let unwritten: u64 =
        report["unwritten"].as_object().expect("unwritten counted").values().map(|v| v.as_u64().unwrap()).sum();
    assert!(unwritten > 0, "{report}");
    let files = segments(&mnt);
    let read = read_with_pypi_mcap(&files);
    let in_file = count(&read[&files[0]]);
    assert_eq!(in_file, report_recorded(&report), "the file holds what the report says");
    let cycles = cfg.loop_.cycles();
    let stalls = json(&rest.join("controller.json"))["counters"]["lockstep_stalls"].as_u64().unwrap();
    for (topic, sent) in [("command", cycles + stalls), ("telemetry", cycles)] {
        let lost: u64 = report["topics"][topic].as_array().unwrap().iter().map(|c| c["lost"].as_u64().unwrap()).sum();
        let u = report["unwritten"][topic].as_u64().unwrap_or(0);
        assert_eq!(in_file[topic] + lost + u, sent, "{topic}: recorded + lost + unwritten = sent");
    }
    // the trajectory file ends in whole rows
    let traj = std::fs::read_to_string(mnt.join("trajectory.csv")).unwrap();
    assert!(traj.ends_with('\n'));
    assert_eq!(traj.lines().count() as u64 - 1, report["trajectory_rows"].as_u64().unwrap());
}

/// A segment cut short inside a chunk (a logger killed in the middle of a checkpoint's
/// write, or a file of an older version that ends in an open chunk) is not a finished MCAP;
/// `repair_segment` (run by the next logger) makes it one that PyPI `mcap` opens, keeping every
/// message of the complete chunks.
#[test]
fn a_segment_cut_inside_a_chunk_is_repaired_into_one_pypi_mcap_opens() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("recording.mcap");
    let total = 600u32;
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        let mut w = mcap::WriteOptions::new().chunk_size(Some(2048)).create(file).unwrap();
        let schema = w.add_schema("finstack.command", "jsonschema", b"{}").unwrap();
        let ch = w.add_channel(schema, "/fin/0/command", "json", &BTreeMap::new()).unwrap();
        for seq in 0..total {
            let header = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: seq,
                log_time: u64::from(seq),
                publish_time: 0,
            };
            let data = serde_json::json!({ "seq": seq, "source_id": 1, "u_v": 0.5 }).to_string();
            w.write_to_known_channel(&header, data.as_bytes()).unwrap();
        }
        w.finish().unwrap();
    }
    let bytes = std::fs::read(&path).unwrap();
    let cut = &bytes[..bytes.len() * 2 / 3];
    std::fs::write(&path, cut).unwrap();
    assert!(!finstack::data::recording::is_finished_mcap(cut));
    let complete = finstack::data::recording::read_recording(&path).len() as u64;
    assert!(complete > 0 && complete < u64::from(total), "{complete} messages in complete chunks");
    assert_eq!(finstack::stack::logger::repair_segment(&path).unwrap(), Some(complete));
    assert!(finstack::data::recording::is_finished_mcap(&std::fs::read(&path).unwrap()));
    assert_eq!(finstack::stack::logger::repair_segment(&path).unwrap(), None, "a finished file is left alone");
    let read = read_with_pypi_mcap(std::slice::from_ref(&path));
    let seqs: Vec<u64> = read[&path]["command"].iter().map(|p| p.1).collect();
    assert_eq!(seqs, (0..complete).collect::<Vec<_>>(), "the first {complete} messages, in order");
}

/// The whole stack on a full disk: `finstack run --out` on a 300 KiB tmpfs. The loop runs to
/// its end, the run fails with one line naming the file and the disk, the summary (which the
/// directory no longer takes) goes to stdout, and what was written stays readable.
#[test]
fn a_full_run_directory_fails_the_run_with_one_line_and_the_summary_on_stdout() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let (mnt, _mounted) = small_tmpfs(dir.path());
    let (cfg_path, cfg) = sine_cfg(dir.path(), "fullrun", 8.0);
    let pfx = prefix("dfr");
    let out = finstack(&["run", "--quiet", "--ipc-prefix", &pfx, "--config"])
        .arg(&cfg_path)
        .arg("--out")
        .arg(&mnt)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let last = stderr.trim().lines().last().unwrap();
    assert!(last.starts_with("error: the run directory is incomplete:"), "{stderr}");
    assert!(last.contains(mnt.to_str().unwrap()) && last.contains("No space left"), "{last}");
    // the summary on stdout: the loop ran every cycle
    let start = stdout.find("\n{").expect("the summary JSON on stdout") + 1;
    let summary: serde_json::Value = serde_json::from_str(stdout[start..].trim()).unwrap();
    assert_eq!(summary["latency_ns"]["response"]["count"].as_u64(), Some(cfg.loop_.cycles()), "every cycle ran");
    assert!(!summary["faults"]["recording_errors"].as_array().unwrap().is_empty());
    assert_eq!(shm_left(&pfx), Vec::<String>::new());
    // what reached the disk opens with the standard reader
    let files = segments(&mnt);
    assert!(!files.is_empty());
    read_with_pypi_mcap(&files);
}
