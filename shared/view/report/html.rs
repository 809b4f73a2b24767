//! The page: one self-contained `report.html` with the run's tables and every figure's SVG
//! inlined, so that it opens anywhere without another file.

use std::fmt::Write as _;
use std::path::Path;

use super::load::RunData;
use super::{read_text, FigureFile, ReportError, FIGURES_DIR, MEASURE_ORDER};
use crate::plot::{format_us, xml_escape};
use finstack_data::attribution::MissEvent;
use finstack_data::summary::RunSummary;
use finstack_rt::latency::Hgrm;

const STYLE: &str = "body{font-family:'DejaVu Sans',Verdana,sans-serif;margin:2em auto;max-width:1250px;color:#222;\
padding:0 1em}h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}\
table{border-collapse:collapse;margin:.6em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}\
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}figure{margin:1.2em 0}\
figure svg{width:100%;height:auto;border:1px solid #ddd}figcaption{font-size:.9em;color:#555}\
.warn{color:#b00;font-weight:bold}pre{background:#f7f7f7;padding:.6em;overflow-x:auto}.meta{color:#555}";

fn esc(s: &str) -> String {
    xml_escape(s)
}

/// An HTML table; cells are escaped.
fn table(headers: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = String::from("<table><tr>");
    for h in headers {
        let _ = write!(s, "<th>{}</th>", esc(h));
    }
    s.push_str("</tr>\n");
    for row in rows {
        s.push_str("<tr>");
        for cell in row {
            let _ = write!(s, "<td>{}</td>", esc(cell));
        }
        s.push_str("</tr>\n");
    }
    s.push_str("</table>\n");
    s
}

fn kv_table(rows: &[(&str, String)]) -> String {
    let rows: Vec<Vec<String>> = rows.iter().map(|(k, v)| vec![k.to_string(), v.clone()]).collect();
    table(&["", "value"], &rows)
}

fn mm(v: f64) -> String {
    format!("{v:.4} mm")
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

pub(super) fn html_page(run: &RunData, figures: &[FigureFile]) -> Result<String, ReportError> {
    let mut body = header_html(run);
    if let Some(s) = &run.summary {
        body += &tracking_html(s, run);
    }
    body += &latency_html(run);
    body += &deadline_html(run);
    body += &figures_html(figures)?;
    body += &faults_html(run);
    body += &hardware_html(run);
    body += &platform_html(run);
    body += &other_sections_html(run);
    Ok(format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>finstack report: {}</title>\n\
         <style>{STYLE}</style>\n</head>\n<body>\n{body}</body>\n</html>\n",
        esc(&run.name)
    ))
}

fn header_html(run: &RunData) -> String {
    let mut s = format!("<h1>finstack report: {}</h1>\n", esc(&run.name));
    let kind = run
        .summary
        .as_ref()
        .map_or_else(|| if run.bench.is_some() { "bench".into() } else { "—".into() }, |s| s.kind.clone());
    let cycles = run.summary.as_ref().map_or_else(|| "—".into(), |s| s.cycles.to_string());
    let _ = writeln!(
        s,
        "<p class=\"meta\">kind <b>{}</b> · {} cycles · directory <code>{}</code> · finstack {}</p>",
        esc(&kind),
        esc(&cycles),
        esc(&run.dir.display().to_string()),
        env!("CARGO_PKG_VERSION")
    );
    if let Some(p) = run.summary.as_ref().and_then(|s| s.platform.as_ref()) {
        let _ = writeln!(s, "<p class=\"meta\">host: {}</p>", esc(&p.host.one_line()));
    }
    if let Some(cfg) = &run.config {
        let _ = writeln!(
            s,
            "<p class=\"meta\">period {} · deadline {} · duration {} s · u_max {} V · discretisation {}</p>",
            format_us(cfg.period_s * 1e6),
            format_us(cfg.deadline_s * 1e6),
            cfg.duration_s,
            cfg.u_max_v,
            esc(&cfg.discretization)
        );
    }
    for n in &run.notes {
        let _ = writeln!(s, "<p class=\"warn\">{}</p>", esc(n));
    }
    s
}

fn tracking_html(s: &RunSummary, run: &RunData) -> String {
    let t = &s.tracking;
    let figure = |v: f64| if t.no_data_after_1s() { "no data (run shorter than 1 s)".to_string() } else { mm(v) };
    let mut rows = vec![
        ("max |r| after 1 s".to_string(), figure(t.max_abs_error_after_1s_mm)),
        ("RMS r after 1 s".to_string(), figure(t.rms_error_after_1s_mm)),
        ("max |ẑ1 − z| after 1 s".to_string(), figure(t.max_abs_observer_error_after_1s_mm)),
    ];
    if let (Some(cfg), Some(traj)) = (&run.config, &run.trajectory) {
        let m = cfg.u_max_v;
        let sat = traj.iter().filter(|r| r.u_v.abs() >= m - 1e-9).count();
        let label = match run.focus_fin {
            Some(id) => format!("cycles with u at ±u_max (fin {id})"),
            None => "cycles with u at ±u_max".to_string(),
        };
        rows.push((label, format!("{sat} of {}", traj.len())));
    }
    let mut html = "<h2>Tracking</h2>\n".to_string();
    if let Some(id) = run.focus_fin.filter(|_| !s.fins.is_empty()) {
        let _ = writeln!(
            html,
            "<p class=\"meta\">{} fins: the figures in this table are the worst fin's (fin {id}, the largest max |r| \
             after 1 s); each fin's are in the table below.</p>",
            s.fins.len()
        );
    }
    if !t.steps.is_empty() {
        // A step reference is judged by its steps; max |r| there is mostly the step size.
        let steps: Vec<Vec<String>> = t
            .steps
            .iter()
            .map(|st| {
                vec![
                    format!("{:.2}", st.t_s),
                    format!("{:.2}", st.target_mm),
                    st.response_time_s.map_or("not settled".into(), |v| format!("{v:.3}")),
                    format!("{:.4}", st.overshoot_mm),
                    format!("{:.6}", st.steady_state_error_mm),
                ]
            })
            .collect();
        html += "<h3>Steps</h3>\n";
        html += &table(
            &["step at (s)", "target (mm)", "response time (s)", "overshoot (mm)", "steady-state error (mm)"],
            &steps,
        );
        html += "<h3>Whole run</h3>\n<p class=\"meta\">r jumps by the step size at every step, so max |r| is \
                 mostly the largest step.</p>\n";
    }
    let rows: Vec<(&str, String)> = rows.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
    html += &kv_table(&rows);
    html += &fins_html(s);
    html
}

/// The tracking of each fin of a several-fin run (`summary.json` `fins`); empty for one fin.
fn fins_html(s: &RunSummary) -> String {
    if s.fins.is_empty() {
        return String::new();
    }
    let opt = |v: Option<u64>| v.map_or("—".to_string(), |v| v.to_string());
    let rows: Vec<Vec<String>> = s
        .fins
        .iter()
        .map(|f| {
            let t = &f.tracking;
            let mm = |v: f64| if t.no_data_after_1s() { "no data".to_string() } else { format!("{v:.4}") };
            vec![
                f.id.to_string(),
                f.cycles.to_string(),
                mm(t.max_abs_error_after_1s_mm),
                mm(t.rms_error_after_1s_mm),
                mm(t.max_abs_observer_error_after_1s_mm),
                opt(f.held_cycles),
                opt(f.misses),
                f.trajectory.clone(),
            ]
        })
        .collect();
    let headers = [
        "fin",
        "cycles",
        "max |r| after 1 s (mm)",
        "RMS r after 1 s (mm)",
        "max |ẑ1 − z| after 1 s (mm)",
        "held cycles",
        "misses",
        "trajectory",
    ];
    format!("<h3 id=\"fins\">Tracking per fin</h3>\n{}", table(&headers, &rows))
}

/// Latency per measure: from `summary.json`, else from the `.hgrm` files themselves.
fn latency_html(run: &RunData) -> String {
    let headers = ["measure", "count", "min (µs)", "p50 (µs)", "p99 (µs)", "p99.9 (µs)", "p99.99 (µs)", "max (µs)"];
    if let Some(lat) = run.summary.as_ref().and_then(|s| s.latency_ns.as_ref()) {
        let rank = |n: &str| MEASURE_ORDER.iter().position(|m| *m == n).unwrap_or(MEASURE_ORDER.len());
        let mut names: Vec<&String> = lat.keys().collect();
        names.sort_by_key(|n| (rank(n), n.as_str()));
        let rows: Vec<Vec<String>> = names
            .iter()
            .map(|n| {
                let f = &lat[*n];
                vec![
                    (*n).clone(),
                    f.count.to_string(),
                    us(f.min),
                    us(f.p50),
                    us(f.p99),
                    us(f.p999),
                    us(f.p9999),
                    us(f.max),
                ]
            })
            .collect();
        return format!("<h2>Latency</h2>\n{}", table(&headers, &rows));
    }
    if run.hgrms.is_empty() {
        return String::new();
    }
    let q = |h: &Hgrm, p: f64| hgrm_value_at(h, p).map_or("—".into(), |v| format!("{v:.1}"));
    let rows: Vec<Vec<String>> = run
        .hgrms
        .iter()
        .map(|(n, h)| {
            let min = h.rows.first().map_or("—".into(), |r| format!("{:.1}", r.value_us));
            vec![
                n.clone(),
                h.total_count.to_string(),
                min,
                q(h, 0.5),
                q(h, 0.99),
                q(h, 0.999),
                q(h, 0.9999),
                format!("{:.1}", h.max_us),
            ]
        })
        .collect();
    format!("<h2>Latency (from the .hgrm files)</h2>\n{}", table(&headers, &rows))
}

/// The value of the first `.hgrm` row at or above quantile `q`, µs.
pub fn hgrm_value_at(h: &Hgrm, q: f64) -> Option<f64> {
    h.rows.iter().find(|r| r.quantile >= q).map(|r| r.value_us)
}

fn event_rows(events: &[MissEvent]) -> Vec<Vec<String>> {
    events
        .iter()
        .map(|e| {
            vec![
                e.k.to_string(),
                e.release_ns.to_string(),
                us(e.value_ns),
                e.cause.name().to_string(),
                e.core.map_or(String::new(), |c| c.to_string()),
                us(e.core_stall_ns),
            ]
        })
        .collect()
}

fn deadline_html(run: &RunData) -> String {
    let Some(d) = run.summary.as_ref().and_then(|s| s.deadline.as_ref()) else { return String::new() };
    let cycles = run.summary.as_ref().map_or(0, |s| s.cycles);
    let rows = [
        ("deadline", format_us(d.deadline_ns as f64 / 1000.0)),
        ("misses", d.misses.to_string()),
        ("… by response (controller)", d.response_misses.to_string()),
        ("… by actuation (valve driver)", d.actuation_misses.to_string()),
        ("… the platform's", d.by_cause.platform.to_string()),
        ("… the stack's own", d.by_cause.stack.to_string()),
        ("… unexplained", d.by_cause.unexplained.to_string()),
        ("… by kind and reason", crate::summary_text::details_text(&d.by_detail)),
        ("skipped periods", d.skipped_periods.to_string()),
    ];
    let mut s = format!(
        "<h2>Deadline</h2>\n<p>{}</p>\n{}",
        esc(&crate::summary_text::deadline_headline(d, cycles)),
        kv_table(&rows)
    );
    if !d.sentinels.is_empty() {
        let headers = ["core", "stalls", "longest (µs)", "total (µs)", "steal (µs)", "from"];
        let rows: Vec<Vec<String>> = d
            .sentinels
            .iter()
            .map(|w| {
                let steal = d.steal_ns_by_core.get(&w.core.to_string()).copied().unwrap_or(0);
                vec![
                    w.core.to_string(),
                    w.stalls.to_string(),
                    us(w.longest_stall_ns),
                    us(w.total_stall_ns),
                    us(steal),
                    esc(&w.source),
                ]
            })
            .collect();
        s += "<h3>What the sentinels saw</h3>\n";
        s += &table(&headers, &rows);
    }
    let headers = ["cycle k", "release (ns, CLOCK_MONOTONIC)", "value (µs)", "cause", "core", "core stall (µs)"];
    for (title, events) in [
        ("Response misses by cycle", &d.miss_events),
        ("Actuation misses by cycle", &d.actuation_miss_events),
        ("Skips by cycle", &d.skip_events),
    ] {
        if !events.is_empty() {
            s += &format!("<h3>{title}</h3>\n");
            s += &table(&headers, &event_rows(events));
        }
    }
    s
}

fn figures_html(figures: &[FigureFile]) -> Result<String, ReportError> {
    if figures.is_empty() {
        return Ok(String::new());
    }
    let mut s = String::from("<h2>Figures</h2>\n");
    for f in figures {
        let svg = read_text(&f.svg)?;
        let file = |p: &Path| p.file_name().map_or(String::new(), |n| format!("{FIGURES_DIR}/{}", n.to_string_lossy()));
        let _ = write!(
            s,
            "<figure id=\"fig-{}\">\n{}\n<figcaption>{} — {} and {}</figcaption>\n</figure>\n",
            esc(&f.name),
            svg.trim(),
            esc(&f.title),
            esc(&file(&f.svg)),
            esc(&file(&f.png))
        );
    }
    Ok(s)
}

fn faults_html(run: &RunData) -> String {
    let Some(f) = run.summary.as_ref().and_then(|s| s.faults.as_ref()) else { return String::new() };
    let rows = [
        ("stale states", f.stale_states.to_string()),
        ("held cycles", f.held_cycles.to_string()),
        ("rejected commands", f.rejected_commands.to_string()),
        ("out-of-step valve samples (lockstep)", f.out_of_step.to_string()),
    ];
    let topics: Vec<Vec<String>> = f
        .recorded_samples
        .iter()
        .map(|(t, n)| vec![t.clone(), n.to_string(), f.lost_samples.get(t).copied().unwrap_or(0).to_string()])
        .collect();
    format!("<h2>Faults</h2>\n{}{}", kv_table(&rows), table(&["topic", "recorded", "lost"], &topics))
}

fn hardware_html(run: &RunData) -> String {
    let Some(h) = run.summary.as_ref().and_then(|s| s.hardware.as_ref()) else { return String::new() };
    let c = &h.counters;
    let rows = [
        ("device", h.device.clone()),
        ("source_id", h.source_id.to_string()),
        ("read lead before each release", format!("{:.1} ms", h.read_lead_ns as f64 / 1e6)),
        ("states published / reads", format!("{} / {}", c.states, c.reads)),
        ("timed-out reads / writes", format!("{} / {}", c.timed_out_reads, c.timed_out_writes)),
        ("failed reads / writes", format!("{} / {}", c.failed_reads, c.failed_writes)),
        ("outages / reconnects", format!("{} / {}", c.outages, c.reconnects)),
        (
            "rejected valve values (non-finite / out of range)",
            format!("{} / {}", c.rejected_non_finite, c.rejected_out_of_range),
        ),
        ("silent-valve vents", c.silent_valve_vents.to_string()),
        (
            "reads answered after their release / delayed by a write / skipped",
            format!("{} / {} / {}", c.late_reads, c.reads_delayed_by_write, c.skipped_reads),
        ),
        ("0 V written on exit", if h.zeroed_on_exit { "yes" } else { "no" }.to_string()),
    ];
    let outages: Vec<Vec<String>> = h
        .outages
        .iter()
        .map(|o| {
            vec![
                format!("{:?}", o.fins),
                o.cause.clone(),
                o.outage_ms.map_or("not restored".into(), |ms| format!("{ms:.1}")),
            ]
        })
        .collect();
    let devices: Vec<Vec<String>> = h
        .devices
        .iter()
        .map(|d| {
            let c = &d.counters;
            vec![
                d.device.clone(),
                format!("{:?}", d.fins),
                format!("{} / {}", c.states, c.reads),
                format!("{} / {}", c.timed_out_reads, c.timed_out_writes),
                c.outages.to_string(),
            ]
        })
        .collect();
    let mut s = format!("<h2>Hardware</h2>\n{}", kv_table(&rows));
    if devices.len() > 1 {
        s += &table(&["device", "fins", "states / reads", "timed-out reads / writes", "outages"], &devices);
    }
    if !outages.is_empty() {
        s += &table(&["fins", "outage cause", "length (ms)"], &outages);
    }
    s
}

fn platform_html(run: &RunData) -> String {
    let Some(p) = run.summary.as_ref().and_then(|s| s.platform.as_ref()) else { return String::new() };
    let h = &p.host;
    let rows = [
        ("host", h.hostname.clone()),
        ("kernel", format!("{} {}", h.kernel_release, h.kernel_version)),
        ("preemption", h.preempt_model.clone()),
        ("CPU", h.cpu_model.clone()),
        ("cores", h.cores.to_string()),
        ("virtual machine", if h.virtualized { "yes" } else { "no" }.to_string()),
        ("sched_rt_runtime_us", h.sched_rt_runtime_us.map_or("—".into(), |v| v.to_string())),
    ];
    let procs: Vec<Vec<String>> = p
        .processes
        .iter()
        .map(|(name, rt)| {
            vec![
                name.clone(),
                rt.policy.clone(),
                rt.priority.to_string(),
                rt.core.map_or("unpinned".into(), |c| c.to_string()),
                if rt.mlockall { "yes" } else { "NO" }.into(),
                if rt.cpu_dma_latency_held { "yes" } else { "no" }.into(),
                rt.warnings.join("; "),
            ]
        })
        .collect();
    let mut s = format!(
        "<h2>Platform</h2>\n{}{}",
        kv_table(&rows),
        table(&["process", "policy", "priority", "core", "mlockall", "cpu_dma_latency 0", "warnings"], &procs)
    );
    if let Some(a) = p.loop_allocations {
        let _ = writeln!(
            s,
            "<p>controller loop: {} system-allocator calls; {} iceoryx2 per-sample blocks from the fixed pool \
             (high-water {})</p>",
            a.rt_system_allocations, a.pool_allocations, a.pool_high_water
        );
    }
    s
}

/// `bench.json`, which this page has no table for, as pretty JSON.
fn other_sections_html(run: &RunData) -> String {
    let Some(b) = &run.bench else { return String::new() };
    let text = serde_json::to_string_pretty(b).unwrap_or_default();
    format!("<h2>Other data</h2>\n<details><summary>bench.json</summary><pre>{}</pre></details>\n", esc(&text))
}
