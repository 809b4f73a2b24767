//! Housekeeping of a run directory around one `finstack run`: what an earlier run left in it
//! must not be merged into this one's summary, and the reports a process could not write
//! there (a full disk) must still reach [`crate::merge`].

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use finstack_stack::process::REPORT_PREFIX;

/// Removes what an earlier run left in `dir`, so that nothing stale is merged.
pub fn remove_previous_results(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let stale =
            ["controller", "valve", "plant-", "logger", "recording", "trajectory", "summary", "run-clock", "hardware"]
                .iter()
                .any(|p| name.starts_with(p))
                || name.ends_with(".hgrm")
                || name.ends_with(".hist")
                || name.ends_with(".hlog");
        if stale && e.path().is_file() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// The reports the processes of one run printed instead of writing them (`REPORT <name>
/// <json>` on stdout: the run directory would not take them), by file name. Clones share the
/// one collection: each process's stdout is read by a thread of its own.
#[derive(Debug, Clone, Default)]
pub struct PrintedReports(Arc<Mutex<BTreeMap<String, String>>>);

impl PrintedReports {
    /// Keeps the report if `line` is a `REPORT` line; other lines are not reports.
    pub fn take_line(&self, line: &str) {
        if let Some((name, json)) = line.strip_prefix(REPORT_PREFIX).and_then(|r| r.trim_start().split_once(' ')) {
            self.lock().insert(name.to_string(), json.to_string());
        }
    }

    /// Whether a process that just exited printed its report `name`: the thread reading its
    /// stdout may still be at it, so it is allowed a moment.
    pub fn await_report(&self, name: &str) -> bool {
        let end = Instant::now() + Duration::from_millis(500);
        while !self.lock().contains_key(name) {
            if Instant::now() > end {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        true
    }

    /// Every report printed so far.
    pub fn snapshot(&self) -> BTreeMap<String, String> {
        self.lock().clone()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, String>> {
        // A reader thread that panicked leaves whole entries: the map is still usable.
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}
