//! The bench's percentile plot: the platform baseline beside the stack (or the two variants
//! of a `--compare`), from the merged `.hgrm` files just written, so that the plot shows
//! exactly what the files hold.

use std::path::Path;

use super::schema::BenchReport;
use super::{out_err, BenchError};

/// `bench-percentiles.svg/.png`: wake, response and actuation of every kind of phase the
/// bench ran (`baseline`, `cyclictest`, `stack`, or the variants compared), with the deadline.
pub(super) fn write_percentile_plot(dir: &Path, r: &BenchReport) -> Result<(), BenchError> {
    let mut parsed = Vec::new();
    for measure in ["wake", "response", "actuation"] {
        for kind in r.table.get(measure).into_iter().flat_map(|kinds| kinds.keys()) {
            let path = dir.join(format!("{measure}-{kind}.hgrm"));
            if let Ok(text) = std::fs::read_to_string(&path) {
                let label = if kind == "baseline" { "platform baseline" } else { kind.as_str() };
                let hgrm = finstack_rt::latency::parse_hgrm(&text).map_err(|e| out_err(&path, e))?;
                parsed.push((format!("{measure}, {label}"), hgrm));
            }
        }
    }
    let curves: Vec<(&str, &finstack_rt::latency::Hgrm)> = parsed.iter().map(|(l, h)| (l.as_str(), h)).collect();
    let what = match &r.compare {
        Some(c) => format!("--compare {c}"),
        None => "baseline vs stack".to_string(),
    };
    let title = format!(
        "{} at {} Hz, load {}: {what} ({} × {:.0} s)",
        r.config, r.rate_hz, r.tools.load, r.pairs, r.phase_duration_s
    );
    let (svg, png) = (dir.join("bench-percentiles.svg"), dir.join("bench-percentiles.png"));
    finstack_view::plot::percentile_plot(&title, &curves, Some(r.deadline_ns as f64 / 1000.0), &svg, &png)
        .map_err(|e| out_err(&svg, e))
}
