//! The run directory of `finstack sim`: `config.toml`, `trajectory.csv` and `summary.json`,
//! in the same formats `finstack run` leaves, so every reader takes either.

use crate::config::Config;
use crate::data::summary::RunSummary;
use crate::model::metrics::TrackingFigures;
use crate::model::reference::Reference;

/// Simulates `cfg` and writes the run directory `out` (`config.toml`, `trajectory.csv`,
/// `summary.json`). Returns the summary.
pub fn write(cfg: &Config, out: &std::path::Path, progress: impl FnMut(u64, u64)) -> std::io::Result<RunSummary> {
    use std::io::Write;
    let rows = crate::model::sim::simulate(cfg, progress);
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("config.toml"), cfg.to_toml_string())?;
    let mut w = std::io::BufWriter::new(std::fs::File::create(out.join("trajectory.csv"))?);
    crate::data::trajectory::write_trajectory(&mut w, &rows)?;
    w.flush()?;
    let steps = Reference::new(&cfg.reference).steps();
    let summary = RunSummary {
        name: cfg.name.clone(),
        kind: "sim".into(),
        cycles: rows.len() as u64,
        tracking: TrackingFigures::compute(&rows, &steps),
        latency_ns: None,
        deadline: None,
        faults: None,
        platform: None,
        hardware: None,
    };
    summary.write(&out.join("summary.json"))?;
    Ok(summary)
}
