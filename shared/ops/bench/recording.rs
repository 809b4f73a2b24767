//! What a stack phase's recording yields after the run: per-measure interval logs and the
//! command → valve hop. Both are built from the per-cycle stamps the processes publish anyway
//! (telemetry: release, wake, publish, state time; valve: applied), so that the bench adds
//! nothing to the real-time loops.

use std::collections::BTreeMap;
use std::path::Path;

use super::{out_err, BenchError};
use finstack_data::recording::for_each_recorded;
use finstack_rt::latency::LatencyHistogram;
use finstack_wire::recording::epoch_offset_ns;
use finstack_wire::samples::valve_flags::FROM_COMMAND;

/// One `<measure>.hlog` (1 s interval histograms) per stack measure of the run in `run_dir`.
pub(super) fn write_stack_interval_logs(run_dir: &Path, pair: u32) -> Result<(), BenchError> {
    let mut series: BTreeMap<&str, Vec<(u64, u64)>> = BTreeMap::new();
    let mut push = |measure, release, value| series.entry(measure).or_default().push((release, value));
    let telemetry_or_valve = |channel: &str| channel.ends_with("/telemetry") || channel.ends_with("/valve");
    for_each_recorded(run_dir, telemetry_or_valve, |m| match m.topic.as_str() {
        "telemetry" => {
            let (release, wake, publish) = (m.u64("release_ns"), m.u64("wake_ns"), m.u64("publish_ns"));
            push("wake", release, wake.saturating_sub(release));
            push("compute", release, publish.saturating_sub(wake));
            push("response", release, publish.saturating_sub(release));
            let state = m.u64("state_sample_ns");
            if state > 0 {
                push("state_age", release, release.saturating_sub(state));
            }
        }
        "valve" if m.u64("flags") & u64::from(FROM_COMMAND) != 0 => {
            let release = m.u64("release_ns");
            push("actuation", release, m.u64("applied_ns").saturating_sub(release));
        }
        _ => {}
    });
    let offset = epoch_offset_ns();
    for (measure, samples) in &series {
        let path = run_dir.join(format!("{measure}.hlog"));
        let comment = format!("finstack bench pair {pair}: stack {measure} (ns), 1 s intervals, from the recording");
        finstack_rt::latency::write_interval_log(&path, samples, offset, &comment).map_err(|e| out_err(&path, e))?;
    }
    Ok(())
}

/// command published → valve output applied, per cycle: the IPC hop plus the valve driver's
/// wake-up. `None` if the recording pairs no command with its valve sample.
pub(super) fn hop_histogram(run_dir: &Path) -> Option<LatencyHistogram> {
    let mut published: BTreeMap<(Option<u32>, u64), u64> = BTreeMap::new();
    let mut applied: Vec<((Option<u32>, u64), u64)> = Vec::new();
    let telemetry_or_valve = |channel: &str| channel.ends_with("/telemetry") || channel.ends_with("/valve");
    for_each_recorded(run_dir, telemetry_or_valve, |m| match m.topic.as_str() {
        "telemetry" => {
            published.insert((m.fin, m.u64("k")), m.u64("publish_ns"));
        }
        "valve" if m.u64("flags") & u64::from(FROM_COMMAND) != 0 => {
            applied.push(((m.fin, m.u64("command_k")), m.u64("applied_ns")))
        }
        _ => {}
    });
    let mut h = LatencyHistogram::new();
    for (k, a) in applied {
        if let Some(p) = published.get(&k) {
            h.record(a.saturating_sub(*p));
        }
    }
    (!h.histogram().is_empty()).then_some(h)
}
