//! The run directory of `finstack sim`: `config.toml`, `trajectory.csv` and `summary.json`,
//! in the same formats `finstack run` leaves, so every reader takes either. A several-fin
//! config (`[fins] count > 1`) writes `fins/<id>/trajectory.csv` per fin instead, and the
//! fins' tracking in `summary.json`'s `fins`.

use crate::summary::{fin_trajectory_path, worst_tracking, FinSummary, LiveChange, RunSummary};
use finstack_config::Config;
use finstack_model::cycle::TrajectoryRow;
use finstack_model::metrics::TrackingFigures;
use finstack_model::reference::Reference;

fn write_rows(path: &std::path::Path, rows: &[TrajectoryRow]) -> std::io::Result<()> {
    use std::io::Write;
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    crate::trajectory::write_trajectory(&mut w, rows)?;
    w.flush()
}

/// Simulates `cfg` and writes the run directory `out` (`config.toml`, `trajectory.csv` or
/// `fins/<id>/trajectory.csv`, `summary.json`). `progress` gets (k, last_k) of the fin being
/// simulated. Returns the summary.
pub fn write(cfg: &Config, out: &std::path::Path, mut progress: impl FnMut(u64, u64)) -> std::io::Result<RunSummary> {
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("config.toml"), cfg.to_toml_string())?;
    let steps = Reference::from(&cfg.fin_reference(0)).steps();
    let mut fins = Vec::new();
    let mut single = None;
    let mut live_changes = Vec::new();
    for id in cfg.fin_ids() {
        let rows = finstack_model::sim::simulate_logged(&cfg.sim_setup(id), &mut progress, |c| {
            live_changes.push(LiveChange::applied(id, &c, 0));
        });
        let tracking = TrackingFigures::compute(&rows, &steps);
        if cfg.is_multi_fin() {
            let trajectory = fin_trajectory_path(id);
            write_rows(&out.join(&trajectory), &rows)?;
            fins.push(FinSummary {
                id,
                trajectory,
                cycles: rows.len() as u64,
                tracking,
                held_cycles: None,
                misses: None,
            });
        } else {
            write_rows(&out.join("trajectory.csv"), &rows)?;
            single = Some((rows.len() as u64, tracking));
        }
    }
    let (cycles, tracking) = match single {
        Some(one) => one,
        None => (cfg.loop_.cycles(), worst_tracking(&fins).expect("a stack has at least one fin")),
    };
    let summary = RunSummary {
        name: cfg.name.clone(),
        kind: "sim".into(),
        cycles,
        tracking,
        latency_ns: None,
        deadline: None,
        faults: None,
        platform: None,
        hardware: None,
        fins,
        live_changes,
    };
    summary.write(&out.join("summary.json"))?;
    Ok(summary)
}
