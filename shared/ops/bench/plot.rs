//! The bench's percentile plot: the platform baseline beside the stack, from the merged
//! `.hgrm` files just written, so that the plot shows exactly what the files hold.

use std::path::Path;

use super::schema::BenchReport;
use super::{out_err, BenchError};

/// `bench-percentiles.svg/.png`: the platform baseline beside the stack, with the deadline.
pub(super) fn write_percentile_plot(dir: &Path, r: &BenchReport) -> Result<(), BenchError> {
    let wanted = [
        ("wake-baseline", "wake, platform baseline"),
        ("wake-cyclictest", "wake, cyclictest"),
        ("wake-stack", "wake, stack"),
        ("response-stack", "response, stack"),
        ("actuation-stack", "actuation, stack"),
    ];
    let mut parsed = Vec::new();
    for (file, label) in wanted {
        let path = dir.join(format!("{file}.hgrm"));
        if let Ok(text) = std::fs::read_to_string(&path) {
            parsed.push((label, crate::rt::latency::parse_hgrm(&text).map_err(|e| out_err(&path, e))?));
        }
    }
    let curves: Vec<(&str, &crate::rt::latency::Hgrm)> = parsed.iter().map(|(l, h)| (*l, h)).collect();
    let title = format!(
        "{} at {} Hz, load {}: baseline vs stack ({} × {:.0} s)",
        r.config, r.rate_hz, r.tools.load, r.pairs, r.phase_duration_s
    );
    let (svg, png) = (dir.join("bench-percentiles.svg"), dir.join("bench-percentiles.png"));
    crate::view::plot::percentile_plot(&title, &curves, Some(r.deadline_ns as f64 / 1000.0), &svg, &png)
        .map_err(|e| out_err(&svg, e))
}
