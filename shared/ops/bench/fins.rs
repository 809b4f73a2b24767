//! `finstack bench --fins 1,4,12`: how the cost grows with fins, for both layouts of a
//! several-fin stack — one controller process for every fin (`fins-<N>`) and one process set
//! per fin (`fins-<N>-per-fin`, as a lab starts them by hand) — measured in the same pairs
//! as the platform baseline, the two layouts alternating which goes first.

use std::collections::BTreeMap;
use std::path::Path;

use super::schema::{BenchReport, GrowthRow};
use super::{out_err, BenchError, StackVariant};
use finstack_data::attribution::ByCause;
use finstack_rt::latency::{LatencyFigures, LatencyHistogram};

/// The two stack phases of `fins` fins, in the order of pair `pair`.
pub(super) fn variants(fins: u32, pair: u32) -> [StackVariant; 2] {
    let grouped = StackVariant { fins, ..StackVariant::named(&format!("fins-{fins}")) };
    let per_fin = StackVariant { kind: format!("fins-{fins}-per-fin"), per_fin_processes: true, ..grouped.clone() };
    if pair % 2 == 1 {
        [grouped, per_fin]
    } else {
        [per_fin, grouped]
    }
}

/// What the phases of one layout and fin count added up to, beside the merged histograms.
#[derive(Debug, Default)]
pub(super) struct GrowthAcc {
    /// Each phase's compute p50 per fin, ns: the mean over the fins of their own step's p50
    /// (one controller), or the p50 of all the per-fin controllers' cycles.
    compute_per_fin_p50_ns: Vec<f64>,
    /// Process name → CPU ms per second of run, summed over its instances, per phase.
    cpu_ms_per_s: BTreeMap<String, Vec<f64>>,
}

impl GrowthAcc {
    /// Adds a phase's run directory `dir` (its `controller.json`, or each fin's, and the
    /// summary's CPU figures).
    pub(super) fn add_phase(
        &mut self,
        dir: &Path,
        v: &StackVariant,
        summary: &finstack_data::summary::RunSummary,
    ) -> Result<(), BenchError> {
        let p50 = if v.per_fin_processes || v.fins == 1 {
            summary.latency_ns.as_ref().and_then(|l| l.get("compute")).map(|f| f.p50 as f64)
        } else {
            let path = dir.join("controller.json");
            let text = std::fs::read_to_string(&path).map_err(|e| out_err(&path, e))?;
            let report: finstack_stack::controller::ControllerReport =
                serde_json::from_str(&text).map_err(|e| out_err(&path, e))?;
            let fins: Vec<f64> =
                report.fins.iter().filter_map(|f| f.latency_ns.get("compute")).map(|c| c.p50 as f64).collect();
            (!fins.is_empty()).then(|| fins.iter().sum::<f64>() / fins.len() as f64)
        };
        self.compute_per_fin_p50_ns.extend(p50);
        if let Some(p) = &summary.platform {
            for (name, ms) in &p.cpu_ms_per_s {
                self.cpu_ms_per_s.entry(name.clone()).or_default().push(*ms);
            }
        }
        Ok(())
    }
}

/// One row per fin count and layout, in fin order: the merged figures of its phases.
pub(super) fn growth_rows(
    fins: &[u32],
    merged: &BTreeMap<(String, String), LatencyHistogram>,
    by_cause: &BTreeMap<(String, String), ByCause>,
    acc: &BTreeMap<String, GrowthAcc>,
) -> Vec<GrowthRow> {
    let mut rows = Vec::new();
    for &n in fins {
        for v in variants(n, 1) {
            let figures = |measure: &str| -> LatencyFigures {
                merged.get(&(measure.to_string(), v.kind.clone())).map(LatencyHistogram::figures).unwrap_or_default()
            };
            let cause =
                |measure: &str| by_cause.get(&(v.kind.clone(), measure.to_string())).copied().unwrap_or_default();
            let a = acc.get(&v.kind);
            let mean = |xs: &[f64]| if xs.is_empty() { 0.0 } else { xs.iter().sum::<f64>() / xs.len() as f64 };
            rows.push(GrowthRow {
                fins: n,
                layout: if v.per_fin_processes { "per-fin".into() } else { "one-controller".into() },
                kind: v.kind.clone(),
                response: figures("response"),
                actuation: figures("actuation"),
                compute: figures("compute"),
                compute_per_fin_p50_ns: a.map_or(0.0, |a| mean(&a.compute_per_fin_p50_ns)),
                cpu_ms_per_s: a.map_or_else(BTreeMap::new, |a| {
                    a.cpu_ms_per_s.iter().map(|(name, v)| (name.clone(), mean(v))).collect()
                }),
                response_by_cause: cause("response"),
                actuation_by_cause: cause("actuation"),
                compute_added_per_fin_p50_ns: None,
            });
        }
    }
    // What each fin beyond the fewest adds to the cycle's compute p50, layout by layout.
    let fewest: BTreeMap<String, (u32, u64)> = rows.iter().fold(BTreeMap::new(), |mut m, g| {
        m.entry(g.layout.clone()).or_insert((g.fins, g.compute.p50));
        m
    });
    for g in &mut rows {
        let (n0, c0) = fewest[&g.layout];
        if g.fins > n0 {
            g.compute_added_per_fin_p50_ns = Some((g.compute.p50 as f64 - c0 as f64) / f64::from(g.fins - n0));
        }
    }
    rows
}

/// `fins-growth.svg/.png`: response p99 (and p50) against fins, for both layouts.
pub(super) fn write_growth_plot(dir: &Path, r: &BenchReport) -> Result<(), BenchError> {
    use finstack_view::plot::{time_series_plot, Panel, RefLine, Series, TimeSeriesPlot};
    let layouts = ["one-controller", "per-fin"];
    let x: Vec<f64> = r.fins_growth.iter().filter(|g| g.layout == layouts[0]).map(|g| f64::from(g.fins)).collect();
    if x.is_empty() {
        return Ok(());
    }
    let us = |v: u64| v as f64 / 1000.0;
    let column = |layout: &str, f: &dyn Fn(&GrowthRow) -> f64| -> Vec<f64> {
        r.fins_growth.iter().filter(|g| g.layout == layout).map(f).collect()
    };
    let p99: Vec<Vec<f64>> = layouts.iter().map(|l| column(l, &|g| us(g.response.p99))).collect();
    let p50: Vec<Vec<f64>> = layouts.iter().map(|l| column(l, &|g| us(g.response.p50))).collect();
    let labels = [
        "response p99, one controller for all fins",
        "response p99, a process set per fin",
        "response p50, one controller for all fins",
        "response p50, a process set per fin",
    ];
    let series = vec![
        Series { label: labels[0], y: &p99[0] },
        Series { label: labels[1], y: &p99[1] },
        Series { label: labels[2], y: &p50[0] },
        Series { label: labels[3], y: &p50[1] },
    ];
    let title = format!(
        "{} at {} Hz, load {}: response against fins ({} × {:.0} s per phase)",
        r.config, r.rate_hz, r.tools.load, r.pairs, r.phase_duration_s
    );
    let target = [RefLine { label: "target p99 < 200 µs (12 fins, 1 kHz)", y: 200.0 }];
    let plot = TimeSeriesPlot {
        title: &title,
        x_label: "fins",
        x: &x,
        panels: vec![Panel { y_label: "response (µs)", series, ref_lines: target.to_vec() }],
    };
    let (svg, png) = (dir.join("fins-growth.svg"), dir.join("fins-growth.png"));
    time_series_plot(&plot, &svg, &png).map_err(|e| out_err(&svg, e))
}

/// The growth table `finstack bench --fins` prints.
pub(super) fn growth_table(r: &BenchReport) -> String {
    use std::fmt::Write as _;
    if r.fins_growth.is_empty() {
        return String::new();
    }
    let us = |v: u64| v as f64 / 1000.0;
    let mut s = format!(
        "\ncost growth with fins at {} Hz ({} pair(s) × {:.0} s per phase):\n{:>4} {:<15} {:>8} {:>8} {:>9} {:>8} {:>8} {:>9} {:>8} {:>9} {:>9} {:>11} {:>13}   (µs; CPU ms/s)\n",
        r.rate_hz,
        r.pairs,
        r.phase_duration_s,
        "fins",
        "layout",
        "resp p50",
        "resp p99",
        "resp max",
        "act p50",
        "act p99",
        "act max",
        "comp p50",
        "comp/fin",
        "+comp/fin",
        "CPU ms/s",
        "misses st/pl",
    );
    for g in &r.fins_growth {
        let cpu: f64 = g.cpu_ms_per_s.iter().filter(|(n, _)| !n.starts_with("fin-sentinel")).map(|(_, v)| v).sum();
        let stack = g.response_by_cause.stack + g.actuation_by_cause.stack;
        let platform = g.response_by_cause.platform + g.actuation_by_cause.platform;
        let _ = writeln!(
            s,
            "{:>4} {:<15} {:>8.1} {:>8.1} {:>9.1} {:>8.1} {:>8.1} {:>9.1} {:>8.1} {:>9.2} {:>9} {:>11.1} {:>13}",
            g.fins,
            g.layout,
            us(g.response.p50),
            us(g.response.p99),
            us(g.response.max),
            us(g.actuation.p50),
            us(g.actuation.p99),
            us(g.actuation.max),
            us(g.compute.p50),
            g.compute_per_fin_p50_ns / 1000.0,
            g.compute_added_per_fin_p50_ns.map_or_else(|| "-".to_string(), |ns| format!("{:.2}", ns / 1000.0)),
            cpu,
            format!("{stack}/{platform}"),
        );
    }
    s
}
