// Long file: one concept, merging the processes' reports into summary.json, whose sections are built side by side.
//! The run directory after a run: the processes' reports and every logger segment merged
//! into one `summary.json` (DESIGN.md §6) — recorded and lost samples per topic, the holes
//! between logger segments, and the tracking figures of the cycles that had a measurement.

use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use crate::faults::{Fault, FaultAction, FaultEvent};
use crate::run_error::{output_err, RunError};
use finstack_config::Config;
use finstack_data::attribution::{
    apply_verdict, attribute, attribute_all, by_detail, settle_with_sender, ByCause, Cause, CoreStalls, MissEvent,
};
use finstack_data::recording::{segment_file, RecordedMessage};
use finstack_data::summary::{
    worst_tracking, DeadlineSection, FaultSection, FinSummary, HardwareSection, LiveChange, PlatformSection,
    RecordingGap, RunSummary, SentinelWatch,
};
use finstack_data::trajectory::read_trajectory;
use finstack_model::live::LiveParam;
use finstack_model::metrics::TrackingFigures;
use finstack_model::reference::Reference;
use finstack_rt::latency::{LatencyFigures, Outlier};
use finstack_rt::platform::HostInfo;
use finstack_stack::controller::ControllerReport;
use finstack_stack::hardware::HardwareReport;
use finstack_stack::logger::LoggerReport;
use finstack_stack::plant::PlantReport;
use finstack_stack::sentinel::{self, SentinelReport};
use finstack_stack::valve_driver::ValveReport;
use finstack_wire::samples::{ParamSample, StallSample, TelemetrySample};

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, RunError> {
    let text = std::fs::read_to_string(path).map_err(|e| output_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| output_err(path, e))
}

/// A process's report: its file in `dir`, or else the copy it printed because the file could
/// not be written (noted in `missing`).
fn read_report<T: serde::de::DeserializeOwned>(
    dir: &Path,
    name: &str,
    printed: &BTreeMap<String, String>,
    missing: &mut Vec<String>,
) -> Result<T, RunError> {
    let path = dir.join(name);
    match read_json(&path) {
        Ok(v) => Ok(v),
        Err(e) => match printed.get(name) {
            Some(text) => {
                missing.push(format!("{}: not written (the process printed it on stdout instead)", path.display()));
                serde_json::from_str(text).map_err(|e| output_err(&path, e))
            }
            None => Err(e),
        },
    }
}

/// The logger segments of a run, merged.
struct MergedSegments {
    /// The segments' reports, in order.
    segments: Vec<LoggerReport>,
    /// topic → (recorded, lost), of the topic's own producers.
    per_topic: BTreeMap<String, (u64, u64)>,
    /// topic → samples recorded from foreign publishers (counted apart).
    foreign: BTreeMap<String, u64>,
    /// (topic, publisher) → (recorded, lost) of each of the topic's own publishers.
    per_publisher: BTreeMap<(String, String), (u64, u64)>,
    /// The publishers whose samples were counted as foreign.
    foreign_publishers: std::collections::BTreeSet<String>,
    /// The holes between segments.
    gaps: Vec<RecordingGap>,
    /// Segments that left no report, one line each.
    notes: Vec<String>,
}

/// Merges the logger segments of a run: recorded and lost samples per topic, and the gaps.
fn merge_logger_segments(dir: &Path) -> Result<MergedSegments, RunError> {
    // A logger killed in the middle of a checkpoint leaves a segment cut short, and no
    // restarted logger may have come to repair it: repair every one before reading.
    for path in finstack_data::recording::recording_segments(dir) {
        if let Err(e) = finstack_stack::logger::repair_segment(&path) {
            eprintln!("finstack: warning: cannot repair {}: {e}", path.display());
        }
    }
    // Every logger opens its recording before it is ready; one killed before its first
    // checkpoint left no report: its segment counts as recording nothing, and the producers'
    // counts put what it missed in the tail.
    let mut segments = Vec::new();
    let mut notes = Vec::new();
    let count = finstack_data::recording::recording_segments(dir).len().max(1);
    for n in 0..count as u32 {
        let path = dir.join(segment_file("logger", "json", n));
        if path.exists() {
            segments.push(read_json::<LoggerReport>(&path)?);
        } else {
            notes.push(format!("{}: not written (the logger was killed before its first checkpoint)", path.display()));
            segments.push(LoggerReport {
                segment: n,
                recording: segment_file("recording", "mcap", n),
                trajectory: segment_file("trajectory", "csv", n),
                ..LoggerReport::default()
            });
        }
    }
    let mut per_topic: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let mut foreign: BTreeMap<String, u64> = BTreeMap::new();
    let mut per_publisher = BTreeMap::new();
    let mut foreign_publishers = std::collections::BTreeSet::new();
    let mut gaps = Vec::new();
    for topic in RECORDED_TOPICS {
        // One producer instance (publisher) may span several logger segments.
        let mut by_publisher: BTreeMap<String, Vec<finstack_stack::logger::SourceCounts>> = BTreeMap::new();
        for seg in &segments {
            for c in seg.topics.get(topic).into_iter().flatten() {
                if c.foreign {
                    // a stranger's samples are in the file, but are no producer's of this fin
                    *foreign.entry(topic.to_string()).or_default() += c.recorded;
                    foreign_publishers.insert(c.publisher.clone());
                    continue;
                }
                by_publisher.entry(c.publisher.clone()).or_default().push(c.clone());
            }
        }
        let (mut recorded, mut lost) = (0, 0);
        for (publisher, mut parts) in by_publisher {
            let before = (recorded, lost);
            parts.sort_by_key(|c| c.first_stamp_ns);
            for (i, c) in parts.iter().enumerate() {
                recorded += c.recorded;
                lost += c.lost;
                let Some(prev) = i.checked_sub(1).map(|j| &parts[j]) else { continue };
                if c.first_seq > prev.last_seq + 1 {
                    let n = c.first_seq - prev.last_seq - 1;
                    lost += n;
                    gaps.push(RecordingGap {
                        topic: topic.into(),
                        source_id: c.source_id,
                        from_seq: prev.last_seq + 1,
                        lost: n,
                        after_ns: prev.last_stamp_ns,
                        before_ns: c.first_stamp_ns,
                    });
                } else if c.first_seq <= prev.last_seq {
                    // history re-delivered to the new segment: recorded twice
                    recorded -= (prev.last_seq - c.first_seq + 1).min(c.recorded);
                }
            }
            per_publisher.insert((topic.to_string(), publisher), (recorded - before.0, lost - before.1));
        }
        // What the last logger received but could not write (a full disk) is lost too. An
        // earlier segment's unwritten samples already lie in the gap to the next segment.
        lost += segments.last().and_then(|seg| seg.unwritten.get(topic)).copied().unwrap_or(0);
        if recorded > 0 || lost > 0 {
            per_topic.insert(topic.to_string(), (recorded, lost));
        }
    }
    Ok(MergedSegments { segments, per_topic, foreign, per_publisher, foreign_publishers, gaps, notes })
}

/// The topics a logger records, in the order the summary lists them.
const RECORDED_TOPICS: [&str; 9] =
    ["state", "command", "valve", "telemetry", "params", "control", "control_reply", "stall", "steal"];

/// Every loss counted against what each publisher itself says it sent ([`finstack_wire::tally`]):
/// per topic, the samples the stack's own publishers sent, and what of them no segment
/// recorded nor counts in a gap (before a publisher's first recorded sample, or after its
/// last: a logger that started late, was killed, or stopped first).
struct SentCounts {
    sent: BTreeMap<String, u64>,
    unrecorded: BTreeMap<String, u64>,
    /// Publishers that went uncounted (a full tally page, or none made): their topics' `sent`
    /// is short.
    uncounted_publishers: u64,
}

/// [`SentCounts`] of the fins `cfg` covers from the run's tallies (`run_dir/tally.json`), or
/// `None` when the run left none (a run directory from before tallies). A publisher counts
/// when the logger recorded it as the topic's own sender, or, for one no segment saw, when
/// its node and process are that sender's (what the logger would have checked).
fn sent_counts(cfg: &Config, run_dir: &Path, merged: &MergedSegments) -> Option<SentCounts> {
    use finstack_stack::origin::Sender;
    let tally = finstack_wire::tally::read_run_file(run_dir)?;
    let fins = cfg.fin_ids();
    let cores = cfg.rt.stack_cores();
    let mut out = SentCounts {
        sent: BTreeMap::new(),
        unrecorded: BTreeMap::new(),
        uncounted_publishers: tally.uncounted_publishers,
    };
    for e in &tally.entries {
        let covered = if e.topic == "stall" { cores.contains(&(e.id as usize)) } else { fins.contains(&e.id) };
        if !covered || merged.foreign_publishers.contains(&e.publisher) {
            continue;
        }
        let seen = merged.per_publisher.get(&(e.topic.clone(), e.publisher.clone()));
        let own = seen.is_some()
            || Sender::of_topic(&e.topic, &cfg.controller).is_some_and(|s| s.is(&e.node, &e.process, e.id));
        if !own {
            continue;
        }
        let (recorded, lost) = seen.copied().unwrap_or_default();
        *out.sent.entry(e.topic.clone()).or_default() += e.sent;
        let unrecorded = e.sent.saturating_sub(recorded + lost);
        if unrecorded > 0 {
            *out.unrecorded.entry(e.topic.clone()).or_default() += unrecorded;
        }
    }
    // a publisher the logger recorded that kept no tally (its page could not be made): its
    // topic's `sent` is short, and the summary says so
    let tallied: std::collections::BTreeSet<(&str, &str)> =
        tally.entries.iter().map(|e| (e.topic.as_str(), e.publisher.as_str())).collect();
    out.uncounted_publishers += merged
        .per_publisher
        .keys()
        .filter(|(t, p)| t != "steal" && !tallied.contains(&(t.as_str(), p.as_str())))
        .count() as u64;
    Some(out)
}

/// The trajectory rows of all logger segments, one per cycle, in k order: of the one fin, or
/// of fin `fin` of a several-fin run.
fn merged_trajectory(
    dir: &Path,
    segments: &[LoggerReport],
    fin: Option<u32>,
) -> Result<Vec<finstack_model::cycle::TrajectoryRow>, RunError> {
    let mut rows = Vec::new();
    for seg in segments {
        let file = match fin {
            None => seg.trajectory.clone(),
            Some(id) => match seg.fins.iter().find(|f| f.id == id) {
                Some(f) => f.trajectory.clone(),
                None if seg.segment == 0 => finstack_data::summary::fin_trajectory_path(id),
                None => format!("fins/{id}/{}", segment_file("trajectory", "csv", seg.segment)),
            },
        };
        let path = dir.join(&file);
        if !seg.finished && !path.is_file() {
            continue; // a logger killed before it created the file
        }
        let file = std::fs::File::open(&path).map_err(|e| output_err(&path, e))?;
        rows.extend(read_trajectory(BufReader::new(file)).map_err(|e| output_err(&path, e))?);
    }
    rows.sort_by_key(|r| r.k);
    rows.dedup_by_key(|r| r.k);
    Ok(rows)
}

/// The cycles the controller held (HOLD flag in its telemetry): they had no fresh
/// measurement.
fn held_cycles(recording: &[RecordedMessage], fin: Option<u32>) -> std::collections::BTreeSet<u64> {
    let hold = u64::from(finstack_wire::samples::command_flags::HOLD);
    recording
        .iter()
        .filter(|m| m.topic == "telemetry" && m.u64("flags") & hold != 0 && (fin.is_none() || m.fin == fin))
        .map(|m| m.u64("k"))
        .collect()
}

/// What the producers published after the last logger's last checkpoint, per topic, when
/// that logger was killed and none came after it: its `logger.json` is the checkpoint's, so
/// the tail is the producers' own count of what they published less what the segments
/// recorded or already count as lost. A producer the fault plan restarted left the report of
/// its last instance only, so its topics are not counted here (their loss shows as gaps).
fn unrecorded_tail(
    segments: &[LoggerReport],
    per_topic: &BTreeMap<String, (u64, u64)>,
    events: &[FaultEvent],
    controller: &ControllerReport,
    valve: &ValveReport,
    plant: Option<&PlantReport>,
) -> BTreeMap<String, u64> {
    if segments.last().is_none_or(|s| s.finished) {
        return BTreeMap::new();
    }
    let restarted = |process: &str| {
        events
            .iter()
            .filter_map(|e| e.fault.parse::<Fault>().ok())
            .any(|f| f.action == FaultAction::Restart && f.process == process)
    };
    let mut published = Vec::new();
    if !restarted("fin-controller") {
        published.push(("command", controller.counters.commands_published));
        // one telemetry sample per cycle each fin ran
        let telemetry = if controller.fins.is_empty() {
            controller.counters.cycles
        } else {
            controller.fins.iter().map(|f| f.counters.cycles).sum()
        };
        published.push(("telemetry", telemetry));
    }
    if !restarted("fin-valve") {
        published.push(("valve", valve.counters.samples_published));
    }
    if let Some(p) = plant.filter(|_| !restarted("fin-plant")) {
        published.push(("state", p.counters.states));
    }
    published
        .into_iter()
        .filter_map(|(topic, sent)| {
            let (recorded, lost) = per_topic.get(topic).copied().unwrap_or_default();
            let tail = sent.saturating_sub(recorded + lost);
            (tail > 0).then(|| (topic.to_string(), tail))
        })
        .collect()
}

/// The `sentinel-<core>.json` of each of `cores` that left one, by core: read once, for the
/// attribution and the platform section.
fn read_sentinel_reports(dir: &Path, cores: &[usize]) -> BTreeMap<usize, SentinelReport> {
    cores.iter().filter_map(|&core| read_json(&dir.join(sentinel::report_file(core))).ok().map(|r| (core, r))).collect()
}

/// The sentinels' stalls of the cores in `cores`: each sentinel's report in `reports`, or, for
/// one that left none (killed), its `host/<core>/stall` messages in the recording.
fn sentinel_stalls(
    reports: &BTreeMap<usize, SentinelReport>,
    cores: &[usize],
    recording: &[RecordedMessage],
) -> (CoreStalls, Vec<SentinelWatch>) {
    let mut all = Vec::new();
    let mut watches = Vec::new();
    for &core in cores {
        let (stalls, wakes, threshold_ns, source) = match reports.get(&core) {
            Some(r) => (r.stalls.clone(), r.wakes, r.threshold_ns, "report"),
            None => {
                let recorded: Vec<StallSample> = recording
                    .iter()
                    .filter(|m| m.topic == "stall" && m.u64("core") == core as u64)
                    .filter_map(|m| serde_json::from_value(m.value.clone()).ok())
                    .collect();
                if recorded.is_empty() {
                    continue; // no sentinel on this core, or one that saw nothing and left nothing
                }
                (recorded, 0, 0, "recording")
            }
        };
        watches.push(SentinelWatch {
            core: core as u32,
            threshold_ns,
            wakes,
            stalls: stalls.len() as u64,
            longest_stall_ns: stalls.iter().map(|s| s.late_ns).max().unwrap_or(0),
            total_stall_ns: stalls.iter().map(|s| s.late_ns).sum(),
            source: source.to_string(),
        });
        all.extend(stalls);
    }
    (CoreStalls::from_samples(all), watches)
}

/// The deadline section with every miss and skip attributed ([`finstack_data::attribution`]):
/// a response miss or a skip on the controller's core; an actuation miss on the valve
/// driver's core or the controller's (a late command makes a late actuation).
fn attributed_deadline(
    cfg: &Config,
    sentinel_reports: &BTreeMap<usize, SentinelReport>,
    tracer: Option<&finstack_stack::tracer::TracerReport>,
    controller: &ControllerReport,
    valve: &ValveReport,
    recording: &[RecordedMessage],
) -> DeadlineSection {
    let controller_core = controller.rt.core.unwrap_or(cfg.rt.controller_core) as u32;
    let valve_core = valve.rt.core.unwrap_or(cfg.rt.valve_core()) as u32;
    let (stalls, sentinels) = sentinel_stalls(sentinel_reports, &cfg.rt.stack_cores(), recording);
    let deadline_ns = controller.deadline_ns;
    let period_ns = cfg.loop_.period_ns();
    let mut miss_events = attribute_all(&controller.miss_events, deadline_ns, &[controller_core], &stalls);
    let mut skip_events = attribute_all(&controller.skip_events, period_ns, &[controller_core], &stalls);
    // the kernel trace's verdict on each miss window (`finstack run --trace`)
    for v in tracer.map_or(&[][..], |t| t.verdicts.as_slice()) {
        for e in miss_events.iter_mut().filter(|e| e.k == v.k) {
            apply_verdict(e, deadline_ns, v);
        }
        for e in skip_events.iter_mut().filter(|e| e.k == v.k) {
            apply_verdict(e, period_ns, v);
        }
    }
    // A late command makes a late actuation: an actuation miss of a cycle whose response
    // missed takes that miss's cause; the others are the hop's, from the command's write on,
    // split by the valve driver's own clocks (and the sentinels' stalls), and an ordinary hop
    // after a response that spent the budget is settled with that response's own evidence
    // (its telemetry).
    let actuation_miss_events: Vec<MissEvent> = valve
        .miss_events
        .iter()
        .map(|m| {
            let mut e = attribute(m, deadline_ns, &[valve_core, controller_core], &stalls);
            if let Some(r) = miss_events.iter().find(|r| r.k == m.k) {
                (e.cause, e.kind, e.reason, e.shares) = (r.cause, r.kind, r.reason, r.shares);
            } else if let Some(t) = e.evidence.woken_by_ns.gt(&0).then(|| cycle_telemetry(recording, m.k)).flatten() {
                let response = Outlier::new(m.k, t.release_ns, t.publish_ns.saturating_sub(t.release_ns));
                let sender = attribute(&response.with_evidence(t.evidence()), deadline_ns, &[controller_core], &stalls);
                settle_with_sender(&mut e, &sender);
            }
            e
        })
        .collect();
    let misses = controller.counters.misses + valve.counters.misses;
    let mut by_cause = ByCause::of(&miss_events);
    by_cause.merge(&ByCause::of(&actuation_miss_events));
    // misses beyond the events kept have no evidence: unexplained
    by_cause.add(Cause::Unexplained, misses.saturating_sub(by_cause.total()));
    let by_detail = by_detail(miss_events.iter().chain(&actuation_miss_events));
    DeadlineSection {
        deadline_ns,
        misses,
        response_misses: controller.counters.misses,
        actuation_misses: valve.counters.misses,
        by_cause,
        by_detail,
        skipped_periods: controller.counters.skipped_periods,
        skips_by_cause: ByCause::of(&skip_events),
        miss_events,
        actuation_miss_events,
        skip_events,
        sentinels,
        steal_ns_by_core: BTreeMap::new(),
    }
}

/// The controller's telemetry of cycle `k` in the recording (any fin's: every fin's sample of
/// a cycle carries the same evidence), if it was recorded and kept.
fn cycle_telemetry(recording: &[RecordedMessage], k: u64) -> Option<TelemetrySample> {
    recording
        .iter()
        .filter(|m| m.topic == "telemetry" && m.u64("k") == k)
        .find_map(|m| serde_json::from_value::<TelemetrySample>(m.value.clone()).ok())
        .filter(|t| t.cpu_ns > 0)
}

/// Builds `summary.json` from what the processes left in `dir`: their report files, or the
/// copies they printed (`printed`, by file name) when the run directory would not take them;
/// `events` are the faults the plan injected.
pub fn merge_results(
    cfg: &Config,
    dir: &Path,
    events: &[FaultEvent],
    printed: &BTreeMap<String, String>,
) -> Result<RunSummary, RunError> {
    merge_in(cfg, dir, dir, events, printed)
}

/// [`merge_results`] of the fins of a run with one process set per fin
/// (`RunOptions::per_fin_processes`): each fin's directory `fins/<id>/` merged as a one-fin
/// run (its `summary.json` written there), with the run's sentinels in `dir`; then the run's
/// summary: each fin's tracking in `fins`, the latency figures of every fin's histograms
/// added up (one sample per fin and cycle), and the fins' misses and faults summed.
pub fn merge_per_fin_results(
    cfg: &Config,
    dir: &Path,
    events: &[FaultEvent],
    printed: &BTreeMap<String, String>,
) -> Result<RunSummary, RunError> {
    let mut fins = Vec::new();
    let mut summaries = Vec::new();
    for id in cfg.fin_ids() {
        let fin_dir = finstack_data::summary::fin_dir(dir, id);
        let mine: Vec<FaultEvent> = events
            .iter()
            .filter(|e| e.fault.parse::<Fault>().is_ok_and(|f| f.fin.is_none_or(|f| f == id)))
            .cloned()
            .collect();
        let s = merge_in(&cfg.for_fin(id), &fin_dir, dir, &mine, printed)?;
        let path = fin_dir.join("summary.json");
        s.write(&path).map_err(|e| output_err(&path, e))?;
        fins.push(FinSummary {
            id,
            trajectory: finstack_data::summary::fin_trajectory_path(id),
            cycles: s.cycles,
            tracking: s.tracking.clone(),
            held_cycles: s.faults.as_ref().map(|f| f.held_cycles),
            misses: s.deadline.as_ref().map(|d| d.response_misses),
        });
        summaries.push(s);
    }
    let mut summary = summaries.first().cloned().expect("a stack has at least one fin");
    summary.live_changes = summaries.iter().flat_map(|s| s.live_changes.iter().copied()).collect();
    // every measure over every fin: the fins' histograms added up
    let mut latency = BTreeMap::new();
    for name in ["wake", "compute", "response", "actuation", "state_age", "wake_co", "response_co"] {
        let mut sum = finstack_rt::latency::LatencyHistogram::new();
        for id in cfg.fin_ids() {
            let path = finstack_data::summary::fin_dir(dir, id).join(format!("{name}.hist"));
            if let Ok(h) = finstack_rt::latency::read_hist_file(&path) {
                sum.add(&h);
            }
        }
        if !name.ends_with("_co") {
            latency.insert(name.to_string(), sum.figures());
        }
        let named = [(name, sum)];
        finstack_rt::latency::write_hgrm_files(dir, &named).map_err(|e| output_err(dir, e))?;
    }
    summary.latency_ns = Some(latency);
    if let Some(d) = summary.deadline.as_mut() {
        for other in summaries.iter().skip(1).filter_map(|s| s.deadline.as_ref()) {
            d.misses += other.misses;
            d.response_misses += other.response_misses;
            d.actuation_misses += other.actuation_misses;
            d.by_cause.merge(&other.by_cause);
            for (detail, n) in &other.by_detail {
                *d.by_detail.entry(detail.clone()).or_insert(0) += n;
            }
            d.skipped_periods += other.skipped_periods;
            d.skips_by_cause.merge(&other.skips_by_cause);
            d.miss_events.extend(other.miss_events.iter().cloned());
            d.actuation_miss_events.extend(other.actuation_miss_events.iter().cloned());
            d.skip_events.extend(other.skip_events.iter().cloned());
        }
    }
    if let Some(f) = summary.faults.as_mut() {
        for other in summaries.iter().skip(1).filter_map(|s| s.faults.as_ref()) {
            f.held_cycles += other.held_cycles;
            f.stale_states += other.stale_states;
            f.watchdog_trips += other.watchdog_trips;
            f.missing_actuation_cycles += other.missing_actuation_cycles;
            for (t, n) in &other.recorded_samples {
                *f.recorded_samples.entry(t.clone()).or_default() += n;
            }
            for (t, n) in &other.foreign_samples {
                *f.foreign_samples.entry(t.clone()).or_default() += n;
            }
            for (t, n) in &other.lost_samples {
                *f.lost_samples.entry(t.clone()).or_default() += n;
            }
            for (t, n) in &other.sent_samples {
                *f.sent_samples.entry(t.clone()).or_default() += n;
            }
            for (t, n) in &other.unrecorded_tail {
                *f.unrecorded_tail.entry(t.clone()).or_default() += n;
            }
            f.recording_errors.extend(other.recording_errors.iter().cloned());
        }
    }
    summary.name = cfg.name.clone();
    summary.cycles = fins.iter().map(|f| f.cycles).max().unwrap_or(0);
    summary.tracking = worst_tracking(&fins).expect("a stack has at least one fin");
    summary.fins = fins;
    Ok(summary)
}

/// [`merge_results`] of the processes' reports in `dir`, with the sentinels' reports in
/// `sentinel_dir` (the run directory; `dir` itself for a one-fin run).
fn merge_in(
    cfg: &Config,
    dir: &Path,
    sentinel_dir: &Path,
    events: &[FaultEvent],
    printed: &BTreeMap<String, String>,
) -> Result<RunSummary, RunError> {
    let mut missing = Vec::new();
    let controller: ControllerReport = read_report(dir, "controller.json", printed, &mut missing)?;
    let valve: ValveReport = read_report(dir, "valve.json", printed, &mut missing)?;
    let merged = merge_logger_segments(dir)?;
    let sent = sent_counts(cfg, sentinel_dir, &merged);
    let MergedSegments { segments, mut per_topic, foreign, gaps, notes, .. } = merged;
    missing.extend(notes);
    // The plant emulators' reports: the one fin's, or each fin's in `fins/<id>/` (summed).
    let plant_file = format!("plant-{}.json", cfg.plant.source_id);
    let plant: Option<PlantReport> = if cfg.is_multi_fin() {
        let reports: Vec<PlantReport> = cfg
            .fin_ids()
            .iter()
            .filter_map(|id| {
                read_json::<PlantReport>(&finstack_data::summary::fin_dir(dir, *id).join(&plant_file)).ok()
            })
            .collect();
        reports.first().cloned().map(|mut sum| {
            for r in &reports[1..] {
                sum.counters.states += r.counters.states;
                sum.counters.valve_samples += r.counters.valve_samples;
                sum.counters.out_of_step += r.counters.out_of_step;
                sum.counters.silent_valve_ticks += r.counters.silent_valve_ticks;
                sum.counters.publish_errors += r.counters.publish_errors;
                sum.counters.foreign_publisher += r.counters.foreign_publisher;
                sum.counters.invalid += r.counters.invalid;
                if let (Some(a), Some(b)) = (sum.loop_allocations.as_mut(), r.loop_allocations) {
                    a.rt_system_allocations += b.rt_system_allocations;
                    a.rt_system_frees += b.rt_system_frees;
                }
                sum.peer_connect.add(r.peer_connect);
                sum.counters.allocations_in_sends.add(r.counters.allocations_in_sends);
            }
            sum
        })
    } else {
        read_json(&dir.join(&plant_file)).ok()
    };
    // The hardware drivers' reports, when they ran (`--plant hardware|both`): the one in `dir`,
    // or one per device in the `fins/<id>/` of its first fin.
    let hardware_path = dir.join("hardware.json");
    let hardware: Vec<(PathBuf, HardwareReport)> = if hardware_path.exists() || printed.contains_key("hardware.json") {
        vec![(dir.to_path_buf(), read_report(dir, "hardware.json", printed, &mut missing)?)]
    } else if cfg.is_multi_fin() {
        cfg.fin_ids()
            .iter()
            .map(|id| finstack_data::summary::fin_dir(dir, *id))
            .filter_map(|d| read_json::<HardwareReport>(&d.join("hardware.json")).ok().map(|r| (d, r)))
            .collect()
    } else {
        Vec::new()
    };
    // What the merge reads of the recording: the stalls, the held cycles, the live changes,
    // the telemetry of the actuation misses' cycles and, for a fault plan's reactions,
    // everything. Without a plan only those messages are kept: a long run of many fins records
    // tens of millions of samples.
    let actuation_miss_ks: std::collections::BTreeSet<u64> = valve.miss_events.iter().map(|m| m.k).collect();
    let recording = if events.is_empty() {
        let hold = u64::from(finstack_wire::samples::command_flags::HOLD);
        let mut kept = Vec::new();
        finstack_data::recording::for_each_recorded(
            dir,
            |channel| channel.ends_with("/stall") || channel.ends_with("/telemetry") || channel.ends_with("/params"),
            |m| {
                let actuation_miss = m.topic == "telemetry" && actuation_miss_ks.contains(&m.u64("k"));
                if m.topic == "stall" || m.topic == "params" || m.u64("flags") & hold != 0 || actuation_miss {
                    kept.push(m);
                }
            },
        );
        kept
    } else {
        finstack_data::recording::read_run_recording(dir)
    };
    let steps = Reference::from(&cfg.fin_reference(0)).steps();
    let fin_tracking = |fin: Option<u32>| -> Result<(u64, TrackingFigures), RunError> {
        let rows = merged_trajectory(dir, &segments, fin)?;
        let held = held_cycles(&recording, fin);
        Ok((rows.len() as u64, TrackingFigures::compute_measured(&rows, &steps, |r| !held.contains(&r.k))))
    };
    let mut fins = Vec::new();
    let (cycles, tracking) = if cfg.is_multi_fin() {
        for id in cfg.fin_ids() {
            let (rows, tracking) = fin_tracking(Some(id))?;
            let report = controller.fins.iter().find(|f| f.id == id);
            fins.push(FinSummary {
                id,
                trajectory: finstack_data::summary::fin_trajectory_path(id),
                cycles: rows,
                tracking,
                held_cycles: report.map(|f| f.counters.held_cycles),
                misses: report.map(|f| f.counters.misses),
            });
        }
        let cycles = fins.iter().map(|f| f.cycles).max().unwrap_or(0);
        (cycles, worst_tracking(&fins).expect("a stack has at least one fin"))
    } else {
        fin_tracking(None)?
    };

    let mut latency: BTreeMap<String, LatencyFigures> = controller.latency_ns.clone();
    latency.extend(valve.latency_ns.clone());
    match hardware.as_slice() {
        [] => {}
        [(_, h)] => latency.extend(h.latency_ns.clone()),
        several => {
            // Several devices: their histograms added up, as the fins' in a per-fin merge.
            for name in ["device_read", "device_write"] {
                let mut sum = finstack_rt::latency::LatencyHistogram::new();
                for (d, _) in several {
                    if let Ok(h) = finstack_rt::latency::read_hist_file(&d.join(format!("{name}.hist"))) {
                        sum.add(&h);
                    }
                }
                latency.insert(name.to_string(), sum.figures());
                finstack_rt::latency::write_hgrm_files(dir, &[(name, sum)]).map_err(|e| output_err(dir, e))?;
            }
        }
    }
    let sentinel_reports = read_sentinel_reports(sentinel_dir, &cfg.rt.stack_cores());
    let tracer = finstack_stack::tracer::TracerReport::read(sentinel_dir);
    let deadline = attributed_deadline(cfg, &sentinel_reports, tracer.as_ref(), &controller, &valve, &recording);
    let unwritten = segments.last().map(|seg| seg.unwritten.clone()).unwrap_or_default();
    let tail = match &sent {
        // what the publishers sent and no segment holds or counts, less what the last logger
        // received but could not write (counted as unwritten)
        Some(sent) => sent
            .unrecorded
            .iter()
            .filter_map(|(t, &n)| {
                let n = n.saturating_sub(unwritten.get(t).copied().unwrap_or(0));
                (n > 0).then(|| (t.clone(), n))
            })
            .collect(),
        None => unrecorded_tail(&segments, &per_topic, events, &controller, &valve, plant.as_ref()),
    };
    for (topic, n) in &tail {
        per_topic.entry(topic.clone()).or_default().1 += n;
    }
    let lost_samples: BTreeMap<String, u64> = per_topic.iter().map(|(t, (_, l))| (t.clone(), *l)).collect();
    let faults = FaultSection {
        stale_states: controller.counters.stale_states,
        held_cycles: controller.counters.held_cycles,
        rejected_commands: valve.counters.rejected,
        rejected_commands_by_reason: BTreeMap::from([
            ("non_finite".to_string(), valve.counters.rejected),
            ("foreign_publisher".to_string(), valve.counters.foreign_publisher),
        ]),
        refused_swaps: controller.counters.refused_controls,
        receive_errors: controller.counters.receive_errors,
        rejected_states: controller.counters.rejected_states,
        foreign_publisher: {
            let mut m = BTreeMap::from([
                ("command/fin-valve".to_string(), valve.counters.foreign_publisher),
                ("valve/fin-controller".to_string(), controller.counters.foreign_valve_samples),
                ("state/fin-controller".to_string(), controller.counters.rejected_states.foreign_publisher),
                ("control/fin-controller".to_string(), controller.counters.foreign_controls),
            ]);
            if let Some(p) = &plant {
                m.insert("valve/fin-plant".to_string(), p.counters.foreign_publisher);
            }
            if !hardware.is_empty() {
                m.insert("valve/fin-hw".to_string(), hardware.iter().map(|(_, h)| h.counters.foreign_publisher).sum());
            }
            m
        },
        invalid_valve_samples: plant.as_ref().map_or(0, |p| p.counters.invalid),
        missing_actuation_cycles: controller.counters.missing_actuation_cycles,
        watchdog_trips: valve.counters.watchdog_trips,
        source_switches: controller.counters.source_switches,
        recorded_samples: per_topic.iter().map(|(t, (r, _))| (t.clone(), *r)).collect(),
        foreign_samples: foreign,
        injected: {
            let mut injected = crate::faults::analyse(events, &recording, &lost_samples);
            crate::faults::classify_stalls(&mut injected, events, &deadline);
            injected
        },
        lost_samples,
        recording_gaps: gaps,
        logger_segments: segments.len() as u32,
        unrecorded_tail: tail,
        unwritten_samples: unwritten,
        sent_samples: sent.as_ref().map(|s| s.sent.clone()).unwrap_or_default(),
        uncounted_publishers: sent.as_ref().map_or(0, |s| s.uncounted_publishers),
        recording_errors: segments
            .iter()
            .flat_map(|seg| seg.write_errors.iter().map(|e| dir.join(e).display().to_string()))
            .chain(missing)
            .collect(),
        out_of_step: plant.as_ref().map_or(0, |p| p.counters.out_of_step),
    };
    let mut processes = BTreeMap::new();
    processes.insert("fin-controller".to_string(), controller.rt.clone());
    processes.insert("fin-valve".to_string(), valve.rt.clone());
    if let Some(p) = &plant {
        processes.insert("fin-plant".to_string(), p.rt.clone());
    }
    if let Some((_, h)) = hardware.first() {
        processes.insert("fin-hw".to_string(), h.rt.clone());
    }
    if let Some(rt) = segments.last().and_then(|l| l.rt.as_ref()) {
        processes.insert("fin-logger".to_string(), rt.clone());
    }
    let mut rt_loops = BTreeMap::new();
    let mut loop_of =
        |name: &str, stats: Option<finstack_rt::alloc::RtAllocStats>, peer: finstack_rt::alloc::SystemCalls| {
            if let Some(stats) = stats {
                rt_loops.insert(name.to_string(), finstack_data::summary::LoopAllocations::new(stats, peer));
            }
        };
    let mut controller_peer = controller.peer_lookups;
    controller_peer.allocations += controller.counters.allocations_in_sends;
    loop_of("fin-controller", controller.loop_allocations, controller_peer);
    loop_of("fin-valve", valve.loop_allocations, valve.peer_connect);
    if let Some(p) = &plant {
        loop_of("fin-plant", p.loop_allocations, p.peer_connect);
    }
    for (i, (_, h)) in hardware.iter().enumerate() {
        let peer =
            finstack_rt::alloc::SystemCalls { allocations: h.counters.ipc_allocations, frees: h.counters.ipc_frees };
        // One loop per device: `fin-hw`, `fin-hw-1`, … in the order of their first fins.
        let name = if i == 0 { "fin-hw".to_string() } else { format!("fin-hw-{i}") };
        loop_of(&name, h.loop_allocations, peer);
    }
    for (core, r) in &sentinel_reports {
        loop_of(&format!("fin-sentinel-{core}"), r.loop_allocations, r.peer_connect);
    }
    for (core, r) in sentinel_reports {
        processes.insert(format!("fin-sentinel-{core}"), r.rt);
    }
    let platform = PlatformSection {
        host: HostInfo::current(),
        processes,
        loop_allocations: controller.loop_allocations,
        loop_allocations_in_sends: controller.counters.allocations_in_sends,
        rt_loops,
        cpu_ms_per_s: BTreeMap::new(),
        settings: None,
    };
    Ok(RunSummary {
        name: cfg.name.clone(),
        kind: "run".into(),
        cycles,
        tracking,
        latency_ns: Some(latency),
        deadline: Some(deadline),
        faults: Some(faults),
        platform: Some(platform),
        hardware: HardwareSection::of_devices(hardware.into_iter().map(|(_, h)| h.into_device()).collect()),
        fins,
        live_changes: recorded_live_changes(&recording),
    })
}

/// Every live change of the run, from the recording's `/fin/<id>/params` (every controller
/// instance's: one killed by a fault left no report), in the order applied.
fn recorded_live_changes(recording: &[RecordedMessage]) -> Vec<LiveChange> {
    let mut seen = std::collections::BTreeSet::new();
    let mut changes: Vec<(u64, LiveChange)> = recording
        .iter()
        .filter(|m| m.topic == "params")
        .filter_map(|m| {
            let p: ParamSample = serde_json::from_value(m.value.clone()).ok()?;
            let param = LiveParam::from_code(p.param)?;
            let origin = p.change_origin();
            // A restarted logger is handed the last sample of each topic again.
            seen.insert((m.fin, p.seq, p.applied_ns)).then_some(())?;
            let change = LiveChange {
                fin: m.fin?,
                k: p.k,
                param,
                from: p.from,
                to: p.to,
                ramp_cycles: p.ramp_cycles,
                origin,
                request_id: p.request_id,
            };
            Some((p.applied_ns, change))
        })
        .collect();
    changes.sort_by_key(|(applied_ns, c)| (*applied_ns, c.fin));
    changes.into_iter().map(|(_, c)| c).collect()
}
