//! `summary.json` (DESIGN.md §6): what a run directory says about its run.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::model::metrics::TrackingFigures;

/// The top level of `summary.json`. `sim` fills `tracking`; `run` adds the latency,
/// deadline, fault and platform sections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// The config's `name`.
    pub name: String,
    /// `sim` or `run`.
    pub kind: String,
    /// Number of cycles (trajectory rows).
    pub cycles: u64,
    /// Tracking figures.
    pub tracking: TrackingFigures,
    /// Everything else a run adds, kept as a JSON object so that each section is defined in
    /// the module that measures it.
    #[serde(flatten)]
    pub sections: serde_json::Map<String, serde_json::Value>,
}

impl RunSummary {
    /// Writes pretty-printed JSON to `path`.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).expect("summary serialises");
        std::fs::write(path, text + "\n")
    }

    /// Reads a `summary.json`.
    pub fn read(path: &Path) -> std::io::Result<Self> {
        let text = std::fs::read_to_string(path)?;
        serde_json::from_str(&text).map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))
    }

    /// A short human-readable tracking table. For a step reference it leads with the steps
    /// (max |r| after 1 s there is mostly the size of a step: r jumps by it at each step); a
    /// run shorter than 1 s says that it has no figures after 1 s instead of printing zeros.
    pub fn tracking_text(&self) -> String {
        let t = &self.tracking;
        let after_1s = if t.no_data_after_1s() {
            "no measured cycle after 1 s (the run is shorter than 1 s, or held throughout)".to_string()
        } else {
            format!(
                "max |r| after 1 s = {:.4} mm, rms = {:.4} mm, max |ẑ1 − y| after 1 s = {:.4} mm",
                t.max_abs_error_after_1s_mm, t.rms_error_after_1s_mm, t.max_abs_observer_error_after_1s_mm
            )
        };
        if t.steps.is_empty() {
            return format!("tracking ({} cycles): {after_1s}\n", self.cycles);
        }
        let mut s = format!("tracking ({} cycles), {} steps:\n", self.cycles, t.steps.len());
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
}
