//! `finstack export --csv` (DESIGN.md §6, §7): every MCAP message becomes one CSV row, the
//! columns keep the sample's field order, and numbers survive exactly — a float read back from
//! `telemetry.csv` has the same bits as the one in `trajectory.csv`, which the logger wrote
//! with Rust's round-trip `{}`. No tolerance is used anywhere: the claim is exactness.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::process::Command;

use finstack::view::export::{export_csv, ExportError, TIME_COLUMNS};

use crate::common::{serial, shm_left};

/// Header and rows of a CSV file.
fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut reader = csv::Reader::from_path(path).unwrap();
    let header = reader.headers().unwrap().iter().map(String::from).collect();
    let rows = reader.records().map(|r| r.unwrap().iter().map(String::from).collect()).collect();
    (header, rows)
}

fn column(header: &[String], name: &str) -> usize {
    header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name} in {header:?}"))
}

/// Writes `dir/recording.mcap` with the given JSON channels: (topic, schema, messages).
fn write_recording(dir: &Path, channels: &[(&str, &str, &[&str])]) {
    let file = BufWriter::new(File::create(dir.join("recording.mcap")).unwrap());
    let mut w = mcap::WriteOptions::new().profile("").create(file).unwrap();
    for (topic, schema, messages) in channels {
        let schema_id = w.add_schema(topic, "jsonschema", schema.as_bytes()).unwrap();
        let id = w.add_channel(schema_id, topic, "json", &BTreeMap::new()).unwrap();
        for (i, m) in messages.iter().enumerate() {
            let i = i as u64;
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: i as u32,
                log_time: 1_000 + i,
                publish_time: 2_000 + i,
            };
            w.write_to_known_channel(&header, m.as_bytes()).unwrap();
        }
    }
    w.finish().unwrap();
}

#[test]
fn export_keeps_field_order_exact_numbers_and_empty_channels() {
    let dir = tempfile::tempdir().unwrap();
    let messages: &[&str] = &[
        r#"{"seq":0,"z_mm":0.1,"note":"a,b"}"#,
        r#"{"note":"say \"hi\"","seq":18446744073709551615,"z_mm":null}"#,
        r#"{"seq":2,"z_mm":0.41000000000000003}"#,
        r#" { "seq" : 3 , "z_mm" : -0.0 , "note" : {"x": [1, 2]} } "#,
    ];
    let alpha_schema = r#"{"type":"object","properties":{"note":{},"seq":{},"z_mm":{}}}"#;
    let empty_schema = r#"{"type":"object","properties":{"zeta":{"type":"number"},"alpha":{"type":"integer"}}}"#;
    write_recording(dir.path(), &[("/fin/5/alpha", alpha_schema, messages), ("/fin/5/empty", empty_schema, &[])]);

    let files = export_csv(dir.path()).unwrap();
    assert_eq!(files, vec![dir.path().join("alpha.csv"), dir.path().join("empty.csv")]);

    let (header, rows) = read_csv(&dir.path().join("alpha.csv"));
    assert_eq!(header, ["log_time_ns", "publish_time_ns", "seq", "z_mm", "note"], "first message's key order");
    let expected = [
        ["1000", "2000", "0", "0.1", "a,b"],
        ["1001", "2001", "18446744073709551615", "", "say \"hi\""],
        ["1002", "2002", "2", "0.41000000000000003", ""],
        ["1003", "2003", "3", "-0.0", r#"{"x": [1, 2]}"#],
    ];
    assert_eq!(rows, expected.map(|r| r.map(String::from).to_vec()).to_vec());

    let (header, rows) = read_csv(&dir.path().join("empty.csv"));
    assert_eq!(header, ["log_time_ns", "publish_time_ns", "zeta", "alpha"], "the schema's property order");
    assert!(rows.is_empty());
}

#[test]
fn export_rejects_a_field_the_first_message_lacked() {
    let dir = tempfile::tempdir().unwrap();
    let messages: &[&str] = &[r#"{"seq":0}"#, r#"{"seq":1,"extra":3}"#];
    write_recording(dir.path(), &[("/fin/1/state", "{}", messages)]);
    match export_csv(dir.path()) {
        Err(ExportError::UnexpectedField { topic, index, field }) => {
            assert_eq!((topic.as_str(), index, field.as_str()), ("/fin/1/state", 1, "extra"));
        }
        other => panic!("expected UnexpectedField, got {other:?}"),
    }
}

#[test]
fn export_of_a_directory_without_recording_is_a_read_error() {
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(export_csv(dir.path()), Err(ExportError::Read { .. })));
}

/// Messages per topic (last topic component) in an MCAP file.
fn mcap_counts(path: &Path) -> BTreeMap<String, usize> {
    let bytes = std::fs::read(path).unwrap();
    let mut counts = BTreeMap::new();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        // keyed as the export names the files: `telemetry`, `host1_stall`, …
        let name = finstack::view::export::csv_file_name(&msg.unwrap().channel.topic);
        *counts.entry(name.trim_end_matches(".csv").to_string()).or_insert(0) += 1;
    }
    counts
}

/// A 2 s run of the real stack, exported: one row per recorded message on each topic,
/// telemetry's `k` is 0, 1, …, N − 1, and its floats equal trajectory.csv's bit for bit.
#[test]
fn export_of_a_live_run_has_one_row_per_message() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("short.toml");
    std::fs::write(&config, "name = \"export\"\n[loop]\nduration_s = 2.0\n").unwrap();
    let run = dir.path().join("run");
    let prefix = format!("te{}_", std::process::id());
    let out = Command::new(env!("CARGO_BIN_EXE_finstack"))
        .args(["run", "--quiet", "--config", config.to_str().unwrap(), "--ipc-prefix", &prefix, "--out"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "finstack run failed: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(shm_left(&prefix), Vec::<String>::new());

    let files = export_csv(&run).unwrap();
    let counts = mcap_counts(&run.join("recording.mcap"));
    // Lockstep: every one of the duration_s / period_s + 1 cycles (2 s at 100 Hz: 201) sends
    // a telemetry sample and a command, the valve applies each command and the plant answers
    // each with a state, so every topic has at least one message per cycle.
    let cycles = finstack::Config::load(Some(&config)).unwrap().loop_.cycles();
    for topic in ["command", "state", "telemetry", "valve"] {
        let n = counts.get(topic).copied().unwrap_or(0);
        assert!(n as u64 >= cycles, "{topic}: {n} messages in a run of {cycles} cycles");
        let (header, _) = read_csv(&run.join(format!("{topic}.csv")));
        assert_eq!(header[2], "seq", "{topic}: fields in struct order");
    }
    for topic in counts.keys() {
        assert!(files.contains(&run.join(format!("{topic}.csv"))), "{topic} has a CSV");
    }
    for file in &files {
        let topic = file.file_stem().unwrap().to_str().unwrap();
        let (header, rows) = read_csv(file);
        assert_eq!(header[..2], TIME_COLUMNS, "{topic}");
        assert_eq!(rows.len(), counts.get(topic).copied().unwrap_or(0), "{topic}: one row per message");
    }

    let (header, rows) = read_csv(&run.join("telemetry.csv"));
    let k = column(&header, "k");
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row[k], i.to_string(), "telemetry row {i}");
    }
    let (traj_header, traj_rows) = read_csv(&run.join("trajectory.csv"));
    assert_eq!(traj_rows.len(), rows.len());
    for name in &traj_header {
        let (a, b) = (column(&header, name), column(&traj_header, name));
        for (row, traj) in rows.iter().zip(&traj_rows) {
            let (x, y): (f64, f64) = (row[a].parse().unwrap(), traj[b].parse().unwrap());
            assert_eq!(x.to_bits(), y.to_bits(), "{name}: {} vs {}", row[a], traj[b]);
        }
    }
}
