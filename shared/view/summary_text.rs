//! `summary.json` as text: the table `finstack run` prints and the report's headline. The
//! schema is `finstack_data::summary`; only its rendering lives here.

use std::fmt::Write as _;

use finstack_data::attribution::MissEvent;
use finstack_data::summary::{DeadlineSection, HardwareSection, RunSummary};

/// A short human-readable tracking table. For a step reference it leads with the steps
/// (max |r| after 1 s there is mostly the size of a step: r jumps by it at each step); a
/// run shorter than 1 s says that it has no figures after 1 s instead of printing zeros.
pub fn tracking_text(summary: &RunSummary) -> String {
    let t = &summary.tracking;
    let after_1s = if t.no_data_after_1s() {
        "no measured cycle after 1 s (the run is shorter than 1 s, or held throughout)".to_string()
    } else {
        format!(
            "max |r| after 1 s = {:.4} mm, rms = {:.4} mm, max |ẑ1 − y| after 1 s = {:.4} mm",
            t.max_abs_error_after_1s_mm, t.rms_error_after_1s_mm, t.max_abs_observer_error_after_1s_mm
        )
    };
    if !summary.fins.is_empty() {
        let mut s = format!(
            "tracking of {} fins ({} cycles each), worst fin: {after_1s}\n",
            summary.fins.len(),
            summary.cycles
        );
        for f in &summary.fins {
            let t = &f.tracking;
            let _ = writeln!(
                s,
                "  fin {:>2}: max |r| after 1 s = {:.4} mm, rms = {:.4} mm{}",
                f.id,
                t.max_abs_error_after_1s_mm,
                t.rms_error_after_1s_mm,
                f.held_cycles.filter(|h| *h > 0).map_or(String::new(), |h| format!(", {h} cycles held"))
            );
        }
        return s;
    }
    if t.steps.is_empty() {
        return format!("tracking ({} cycles): {after_1s}\n", summary.cycles);
    }
    let mut s = format!("tracking ({} cycles), {} steps:\n", summary.cycles, t.steps.len());
    for st in &t.steps {
        let rt = st.response_time_s.map_or("not settled".to_string(), |v| format!("{v:.3} s"));
        s += &format!(
            "  step at {:>5.2} s to {:>7.2} mm: response {rt}, overshoot {:.4} mm, steady-state error {:.6} mm\n",
            st.t_s, st.target_mm, st.overshoot_mm, st.steady_state_error_mm
        );
    }
    s += &format!("  whole run ({after_1s}; r includes each step's jump)\n");
    s
}

/// The table `finstack run` prints: tracking, latency per measure, deadline, faults and
/// what each process obtained of the machine.
pub fn run_table(summary: &RunSummary) -> String {
    let mut s = tracking_text(summary);
    s +=
        &format!("{:<12} {:>8} {:>10} {:>10} {:>10} {:>10}   (µs)\n", "measure", "count", "p50", "p99", "p99.9", "max");
    let us = |v: u64| v as f64 / 1000.0;
    for name in ["wake", "compute", "response", "actuation", "state_age", "device_read", "device_write"] {
        if let Some(f) = summary.latency_ns.as_ref().and_then(|l| l.get(name)) {
            let _ = writeln!(
                s,
                "{name:<12} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
                f.count,
                us(f.p50),
                us(f.p99),
                us(f.p999),
                us(f.max)
            );
        }
    }
    if let Some(d) = &summary.deadline {
        s += &deadline_headline(d, summary.cycles);
        s.push('\n');
        for (what, events) in
            [("response", &d.miss_events), ("actuation", &d.actuation_miss_events), ("skip", &d.skip_events)]
        {
            if !events.is_empty() {
                let listed: Vec<String> = events.iter().take(10).map(event_text).collect();
                let more = if events.len() > 10 { ", …" } else { "" };
                let _ = writeln!(s, "  {what}: {}{more}", listed.join(", "));
            }
        }
        if !d.sentinels.is_empty() {
            let cores: Vec<String> = d
                .sentinels
                .iter()
                .map(|w| {
                    let steal = d.steal_ns_by_core.get(&w.core.to_string()).copied().unwrap_or(0);
                    format!(
                        "core {}: {} stalls > {:.0} µs, longest {:.2} ms, steal {:.0} ms",
                        w.core,
                        w.stalls,
                        w.threshold_ns as f64 / 1e3,
                        w.longest_stall_ns as f64 / 1e6,
                        steal as f64 / 1e6
                    )
                })
                .collect();
            let _ = writeln!(s, "  sentinels: {}", cores.join("; "));
        }
    }
    if let Some(f) = &summary.faults {
        let lost: u64 = f.lost_samples.values().sum();
        let _ = writeln!(
            s,
            "faults: {} stale states, {} held cycles, {} rejected commands, {} lost samples",
            f.stale_states, f.held_cycles, f.rejected_commands, lost
        );
    }
    if let Some(h) = &summary.hardware {
        s += &hardware_text(h);
    }
    if let Some(p) = &summary.platform {
        let _ = writeln!(s, "host: {}", p.host.one_line());
        for (name, rt) in &p.processes {
            let core = rt.core.map_or("unpinned".to_string(), |c| format!("core {c}"));
            let warn = if rt.warnings.is_empty() {
                String::new()
            } else {
                format!(" — WARNING: {}", rt.warnings.join("; "))
            };
            let mlock = if rt.mlockall { "yes" } else { "NO" };
            let _ = writeln!(s, "  {name:<15} {} {} {core}, mlockall {mlock}{warn}", rt.policy, rt.priority);
        }
        if let Some(a) = p.loop_allocations {
            let in_sends = if p.loop_allocations_in_sends > 0 {
                format!(" ({} inside sends that connected a newly joined subscriber)", p.loop_allocations_in_sends)
            } else {
                String::new()
            };
            let _ = writeln!(
                s,
                "controller loop: {} system-allocator calls{in_sends}; {} iceoryx2 per-sample blocks from the fixed pool (high-water {})",
                a.rt_system_allocations, a.pool_allocations, a.pool_high_water
            );
        }
        if !p.rt_loops.is_empty() {
            let loops: Vec<String> = p
                .rt_loops
                .iter()
                .map(|(name, a)| {
                    let (own, peer) = (a.own(), a.peer_connect);
                    let peer = if peer.is_zero() {
                        String::new()
                    } else {
                        format!(" (+{}/{} peer-connect)", peer.allocations, peer.frees)
                    };
                    format!("{} {}/{}{peer}", name.trim_start_matches("fin-"), own.allocations, own.frees)
                })
                .collect();
            let _ = writeln!(s, "RT loop allocations/frees: {}", loops.join(", "));
        }
    }
    s
}

/// The deadline proof in one line: `N cycles, M misses: U unexplained, P the platform's,
/// S the stack's (kinds and reasons)`, and the skipped periods. The unexplained count comes
/// first: it is the figure of merit.
pub fn deadline_headline(d: &DeadlineSection, cycles: u64) -> String {
    let b = &d.by_cause;
    let details = if d.by_detail.is_empty() { String::new() } else { format!(" ({})", details_text(&d.by_detail)) };
    let watched = if d.sentinels.is_empty() { " (no sentinel watched)" } else { "" };
    format!(
        "deadline {:.3} ms: {cycles} cycles, {} misses (response {}, actuation {}): {} unexplained, {} the platform's, {} the stack's{details}; {} skipped periods in {} skips ({} platform, {} stack, {} unexplained){watched}",
        d.deadline_ns as f64 / 1e6,
        d.misses,
        d.response_misses,
        d.actuation_misses,
        b.unexplained,
        b.platform,
        b.stack,
        d.skipped_periods,
        d.skips_by_cause.total(),
        d.skips_by_cause.platform,
        d.skips_by_cause.stack,
        d.skips_by_cause.unexplained,
    )
}

/// `platform/preempted 3, stack/compute 1`: counts by kind and reason.
pub fn details_text(by_detail: &std::collections::BTreeMap<String, u64>) -> String {
    if by_detail.is_empty() {
        return "none".to_string();
    }
    by_detail.iter().map(|(d, n)| format!("{d} {n}")).collect::<Vec<_>>().join(", ")
}

/// One event as the run table lists it:
/// `k=750 13.60 ms [platform/preempted by hog-core1 (812): 13.2 ms platform, 0.1 ms stack]`.
fn event_text(e: &MissEvent) -> String {
    let ms = |ns: u64| ns as f64 / 1e6;
    let by = e.by.as_ref().map_or(String::new(), |b| format!(" by {b}"));
    let stall = if e.core_stall_bound_ns > 0 {
        format!(
            "; core {} stalled {:.2}–{:.2} ms",
            e.core.map_or("?".to_string(), |c| c.to_string()),
            ms(e.core_stall_ns),
            ms(e.core_stall_bound_ns)
        )
    } else {
        String::new()
    };
    let s = &e.shares;
    format!(
        "k={} {:.2} ms [{}{by}: {:.2} ms platform, {:.2} ms stack, {:.2} ms unexplained{stall}]",
        e.k,
        ms(e.value_ns),
        e.detail(),
        ms(s.platform_ns),
        ms(s.stack_ns),
        ms(s.unexplained_ns)
    )
}

/// The lines `finstack run` prints about the device.
pub fn hardware_text(h: &HardwareSection) -> String {
    let c = &h.counters;
    let mut s = format!(
        "hardware {} (source {}): {} states from {} reads ({} timed out, {} failed), {} writes ({} timed out, {} failed)\n",
        h.device,
        h.source_id,
        c.states,
        c.reads,
        c.timed_out_reads,
        c.failed_reads,
        c.writes,
        c.timed_out_writes,
        c.failed_writes
    );
    let _ = writeln!(
        s,
        "  device faults: {} outages, {} reconnects ({} attempts), {} rejected valve values (non-finite {}, out of range {}), {} silent-valve vents",
        c.outages,
        c.reconnects,
        c.reconnect_attempts,
        c.rejected_non_finite + c.rejected_out_of_range,
        c.rejected_non_finite,
        c.rejected_out_of_range,
        c.silent_valve_vents
    );
    let _ = writeln!(
        s,
        "  read timing: {} reads answered after their release, {} delayed by a write, {} skipped, {} re-phases (lead {:.1} ms)",
        c.late_reads,
        c.reads_delayed_by_write,
        c.skipped_reads,
        c.rephased,
        h.read_lead_ns as f64 / 1e6
    );
    if h.devices.len() > 1 {
        for d in &h.devices {
            let c = &d.counters;
            let _ = writeln!(
                s,
                "  device {} (fins {:?}): {} states, {} reads ({} timed out), {} writes ({} timed out), {} outages",
                d.device, d.fins, c.states, c.reads, c.timed_out_reads, c.writes, c.timed_out_writes, c.outages
            );
        }
    }
    for o in h.outages.iter().take(10) {
        let length = o.outage_ms.map_or("not restored".to_string(), |ms| format!("{ms:.1} ms"));
        let fins = if o.fins.is_empty() { String::new() } else { format!(" (fins {:?})", o.fins) };
        let _ = writeln!(s, "  outage{fins}: {} — {length}", o.cause);
    }
    if let Some(a) = h.loop_allocations {
        let _ = writeln!(
            s,
            "  driver loop: {} system-allocator calls, {} frees ({} and {} inside iceoryx2 calls that connected a newly joined peer)",
            a.rt_system_allocations, a.rt_system_frees, c.ipc_allocations, c.ipc_frees
        );
    }
    s
}
