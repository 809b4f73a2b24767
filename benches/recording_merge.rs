//! The merge of a finished run's recording, measured: `cargo bench --bench recording_merge --
//! RUN_DIR` re-merges the processes' reports and the recording into a summary (as
//! `finstack run` does at its end, written nowhere) and prints its wall time and the process's
//! peak RSS (`VmHWM`): the figure of docs/recording.md for a 12-fin 1 kHz 10-minute run.

fn main() {
    let Some(dir) = std::env::args().nth(1).filter(|a| a != "--bench") else {
        eprintln!("usage: cargo bench --bench recording_merge -- RUN_DIR");
        std::process::exit(2);
    };
    let dir = std::path::PathBuf::from(dir);
    let cfg = finstack::Config::load(Some(&dir.join("config.toml"))).unwrap_or_else(|e| {
        eprintln!("recording_merge: {}: {e}", dir.join("config.toml").display());
        std::process::exit(2)
    });
    let started = std::time::Instant::now();
    let summary = finstack::ops::merge::merge_results(&cfg, &dir, &[], &Default::default()).unwrap_or_else(|e| {
        eprintln!("recording_merge: {e}");
        std::process::exit(1)
    });
    let hwm = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).map(|l| l.split_whitespace().nth(1).unwrap_or("0").to_string())
        })
        .and_then(|kb| kb.parse::<u64>().ok())
        .unwrap_or(0);
    let recorded: u64 = summary.faults.as_ref().map_or(0, |f| f.recorded_samples.values().sum());
    println!(
        "{{\"dir\": {:?}, \"merge_s\": {:.1}, \"peak_rss_mb\": {:.1}, \"recorded_samples\": {recorded}}}",
        dir.display().to_string(),
        started.elapsed().as_secs_f64(),
        hwm as f64 / 1024.0
    );
}
