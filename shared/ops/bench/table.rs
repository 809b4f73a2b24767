//! The side-by-side table `finstack bench` prints on stdout: the merged figures in µs, the
//! pair ratios, the late cycles by number, the IPC hop and the IPC ping-pong, one line each, for a reader who
//! wants the verdict without opening `bench.json`.

use super::schema::BenchReport;

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

/// The side-by-side table `finstack bench` prints.
pub fn bench_table(r: &BenchReport) -> String {
    [header(r), figures(r), ratios(r), late_cycles(r), super::fins::growth_table(r), ipc_hop(r), ipc_ping_pong(r)]
        .concat()
}

fn header(r: &BenchReport) -> String {
    format!(
        "finstack bench: {} at {} Hz, {} pair(s) × {:.0} s per phase, load {} ({}), deadline {:.3} ms\nhost: {}\n",
        r.config,
        r.rate_hz,
        r.pairs,
        r.phase_duration_s,
        r.tools.load,
        r.tools.stress_ng,
        r.deadline_ns as f64 / 1e6,
        r.host.one_line()
    )
}

fn figures(r: &BenchReport) -> String {
    let mut s = format!(
        "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>8}   (µs)\n",
        "measure", "count", "p50", "p99", "p99.9", "p99.99", "max", "miss/M"
    );
    for (measure, kinds) in &r.table {
        for (kind, f) in kinds {
            let l = f.latency;
            s += &format!(
                "{:<22} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.1} {:>8.1}\n",
                format!("{measure} ({kind})"),
                l.count,
                us(l.p50),
                us(l.p99),
                us(l.p999),
                us(l.p9999),
                us(l.max),
                f.misses_per_million
            );
        }
    }
    s
}

fn ratios(r: &BenchReport) -> String {
    r.ratios
        .iter()
        .map(|p| {
            format!(
                "pair {}: stack/baseline wake p50 {:.2}, p99 {:.2}, p99.9 {:.2}\n",
                p.pair, p.wake_p50, p.wake_p99, p.wake_p999
            )
        })
        .collect()
}

/// The first ten late cycles of each phase that had any: enough to find them in the recording.
fn late_cycles(r: &BenchReport) -> String {
    let mut s = String::new();
    for ph in r.phases.iter().filter(|p| !p.miss_events.is_empty() || p.skipped_periods > 0) {
        let ks: Vec<String> =
            ph.miss_events.iter().take(10).map(|o| format!("k={} ({:.1} ms)", o.k, o.value_ns as f64 / 1e6)).collect();
        s += &format!(
            "pair {} {}: {} late cycles, {} skipped periods: {}\n",
            ph.pair,
            ph.kind,
            ph.miss_events.len(),
            ph.skipped_periods,
            ks.join(", ")
        );
    }
    s
}

fn ipc_hop(r: &BenchReport) -> String {
    if r.ipc.is_empty() {
        return String::new();
    }
    let mut s = "IPC hop (one way, command sample):\n".to_string();
    for h in &r.ipc {
        let l = h.latency_ns;
        s += &format!(
            "  {:<15} n={:<6} p50 {:>8.2} µs  p99 {:>8.2} µs  max {:>9.2} µs\n",
            h.transport,
            l.count,
            us(l.p50),
            us(l.p99),
            us(l.max)
        );
    }
    s
}

fn ipc_ping_pong(r: &BenchReport) -> String {
    if r.ipc_ping_pong.is_empty() {
        return String::new();
    }
    let mut s = "IPC ping-pong (both sides busy-polling, round trip / 2):\n".to_string();
    for p in &r.ipc_ping_pong {
        let l = p.hop_ns;
        s += &format!(
            "  {:<15} n={:<6} p50 {:>8.2} µs  p99 {:>8.2} µs  max {:>9.2} µs\n",
            p.placement,
            l.count,
            us(l.p50),
            us(l.p99),
            us(l.max)
        );
    }
    s
}
