//! The state of a run that outlives its processes, kept in the run directory so that a
//! restarted controller carries on where its predecessor stopped: the run's clock
//! (`run-clock.json`: t_0, period, last cycle), the state source each fin follows
//! (`following.json`, written on every switch) and the live parameters it runs with
//! (`live-params.json`, written on every change). All are removed when the run ends.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use serde::{Deserialize, Serialize};

use finstack_config::Config;
use finstack_model::live::{LiveParam, ParamChange, LIVE_PARAMS};
use finstack_rt::now_ns;

/// The run's clock, shared by every controller instance of one run: written to
/// `run-clock.json` in the run directory by the first instance, read by a restarted one, so
/// that it resumes with the same reference time, cycle index and end instead of starting
/// again at t = 0. Removed when the last cycle has run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunEpoch {
    /// t_0, CLOCK_MONOTONIC ns.
    pub t0_ns: u64,
    /// Period, ns.
    pub period_ns: u64,
    /// Index of the last cycle.
    pub last_k: u64,
}

/// The file of [`RunEpoch`] in the run directory.
pub const RUN_CLOCK_FILE: &str = "run-clock.json";

impl RunEpoch {
    /// The epoch of a run still going on in `dir` with this config's timing, if any: its end
    /// lies in the future (CLOCK_MONOTONIC is per boot, so a file from before a reboot or of a
    /// finished run never matches).
    pub fn resume(dir: &Path, cfg: &Config) -> Option<RunEpoch> {
        let text = std::fs::read_to_string(dir.join(RUN_CLOCK_FILE)).ok()?;
        let e: RunEpoch = serde_json::from_str(&text).ok()?;
        let same = e.period_ns == cfg.loop_.period_ns() && e.last_k == cfg.loop_.last_k();
        (same && e.end_ns() > now_ns() + e.period_ns && e.t0_ns <= now_ns()).then_some(e)
    }

    /// A new run starting at `t0_ns`, written to `dir`.
    pub fn begin(dir: &Path, cfg: &Config, t0_ns: u64) -> std::io::Result<RunEpoch> {
        let e = RunEpoch { t0_ns, period_ns: cfg.loop_.period_ns(), last_k: cfg.loop_.last_k() };
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join(RUN_CLOCK_FILE), serde_json::to_string(&e).map_err(std::io::Error::other)?)?;
        Ok(e)
    }

    /// Removes the file: the run is over.
    pub fn finish(dir: &Path) {
        let _ = std::fs::remove_file(dir.join(RUN_CLOCK_FILE));
    }

    /// The release time of the last cycle, ns.
    pub fn end_ns(&self) -> u64 {
        self.t0_ns + self.last_k * self.period_ns
    }

    /// The first release index whose time is at least one period after `now_ns`.
    pub fn next_index_after(&self, now_ns: u64) -> u64 {
        (now_ns.saturating_sub(self.t0_ns) / self.period_ns) + 2
    }
}

/// The file of [`FollowedSources`] in the run directory.
pub const FOLLOWING_FILE: &str = "following.json";

/// The state source (`source_id`) each fin of a run follows: written by the controller on
/// every switch (its initial choice included), read by a restarted one, which follows what its
/// predecessor followed rather than what it was started with.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FollowedSources {
    /// Fin id → the `source_id` it follows.
    pub fins: BTreeMap<u32, u32>,
}

impl FollowedSources {
    /// The sources of the run in `dir`, if the file is there and readable.
    pub fn load(dir: &Path) -> Option<FollowedSources> {
        serde_json::from_str(&std::fs::read_to_string(dir.join(FOLLOWING_FILE)).ok()?).ok()
    }

    /// Writes the file whole (a temporary file renamed over it, so that a reader never sees
    /// half of one).
    pub fn store(&self, dir: &Path) -> std::io::Result<()> {
        store_json(dir, FOLLOWING_FILE, self)
    }

    /// Removes the file: the run is over.
    pub fn finish(dir: &Path) {
        let _ = std::fs::remove_file(dir.join(FOLLOWING_FILE));
    }
}

/// The file of [`LiveValues`] in the run directory.
pub const LIVE_FILE: &str = "live-params.json";

/// The live parameters each fin of a run runs with — the target of the last change of each
/// one that changed (`finstack set`, `[[schedule]]`): written by the controller on every
/// change, taken over by a restarted one at once.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LiveValues {
    /// Fin id → parameter → value.
    pub fins: BTreeMap<u32, BTreeMap<LiveParam, f64>>,
}

impl LiveValues {
    /// The values of the run in `dir`, if the file is there and readable.
    pub fn load(dir: &Path) -> Option<LiveValues> {
        serde_json::from_str(&std::fs::read_to_string(dir.join(LIVE_FILE)).ok()?).ok()
    }

    /// Fin `fin`'s values as changes.
    pub fn of_fin(&self, fin: u32) -> Vec<ParamChange> {
        self.fins
            .get(&fin)
            .map_or_else(Vec::new, |m| m.iter().map(|(&param, &value)| ParamChange { param, value }).collect())
    }

    /// Removes the file: the run is over.
    pub fn finish(dir: &Path) {
        let _ = std::fs::remove_file(dir.join(LIVE_FILE));
    }
}

/// Writes `value` as JSON to `name` in `dir`, whole (a temporary file renamed over it, so that
/// a reader never sees half of one).
fn store_json(dir: &Path, name: &str, value: &impl Serialize) -> std::io::Result<()> {
    let tmp = dir.join(format!("{name}.tmp"));
    std::fs::write(&tmp, serde_json::to_string(value).map_err(std::io::Error::other)?)?;
    std::fs::rename(tmp, dir.join(name))
}

/// No source followed yet, in a [`RunStateShare`] slot; no value set, in a live slot.
const NONE: u64 = u64::MAX;

/// One fin's slots in a [`RunStateShare`].
#[derive(Debug)]
struct FinSlots {
    fin: u32,
    followed: AtomicU64,
    /// f64 bits per [`LiveParam::ALL`] entry ([`NONE`]: unchanged).
    live: [AtomicU64; LIVE_PARAMS],
}

/// What a running controller persists of its run, shared between the control loop (which
/// stores a fin's followed source or a changed live parameter with one relaxed atomic store:
/// no lock, no I/O) and the controller's recorder thread ([`RunStateShare::record_in`]),
/// which writes [`FOLLOWING_FILE`] and [`LIVE_FILE`].
#[derive(Debug)]
pub struct RunStateShare {
    fins: Vec<FinSlots>,
    stop: AtomicBool,
}

impl RunStateShare {
    /// Slots for the fins `ids`, nothing followed or changed yet.
    pub fn new(ids: &[u32]) -> Arc<RunStateShare> {
        Arc::new(RunStateShare {
            fins: ids
                .iter()
                .map(|&fin| FinSlots {
                    fin,
                    followed: AtomicU64::new(NONE),
                    live: std::array::from_fn(|_| AtomicU64::new(NONE)),
                })
                .collect(),
            stop: AtomicBool::new(false),
        })
    }

    fn slots(&self, fin: u32) -> Option<&FinSlots> {
        self.fins.iter().find(|s| s.fin == fin)
    }

    /// Fin `fin` now follows `source` (real-time safe: an atomic store).
    pub fn set(&self, fin: u32, source: u32) {
        if let Some(s) = self.slots(fin) {
            s.followed.store(u64::from(source), Ordering::Relaxed);
        }
    }

    /// Fin `fin` now runs with `param` = `value` (real-time safe: an atomic store).
    pub fn set_live(&self, fin: u32, param: LiveParam, value: f64) {
        if let Some(s) = self.slots(fin) {
            let i = LiveParam::ALL.iter().position(|p| *p == param).expect("every parameter has a slot");
            s.live[i].store(value.to_bits(), Ordering::Relaxed);
        }
    }

    /// What every fin follows now (fins that follow nothing yet are left out).
    pub fn snapshot(&self) -> FollowedSources {
        let fins = self
            .fins
            .iter()
            .filter_map(|s| {
                let v = s.followed.load(Ordering::Relaxed);
                (v != NONE).then_some((s.fin, v as u32))
            })
            .collect();
        FollowedSources { fins }
    }

    /// The live values every fin runs with now (those changed so far).
    pub fn live_snapshot(&self) -> LiveValues {
        let mut fins = BTreeMap::new();
        for s in &self.fins {
            let changed: BTreeMap<LiveParam, f64> = LiveParam::ALL
                .iter()
                .zip(&s.live)
                .filter_map(|(p, v)| {
                    let bits = v.load(Ordering::Relaxed);
                    (bits != NONE).then(|| (*p, f64::from_bits(bits)))
                })
                .collect();
            if !changed.is_empty() {
                fins.insert(s.fin, changed);
            }
        }
        LiveValues { fins }
    }

    /// Starts the thread that writes [`FOLLOWING_FILE`] and [`LIVE_FILE`] in `dir` whenever
    /// what they hold changes (looked at every [`RECORD_POLL`]), on SCHED_OTHER and on `core`,
    /// off the real-time loop's. [`RunStateShare::stop_recording`] ends it after a last write.
    pub fn record_in(self: &Arc<Self>, dir: &Path, core: usize) -> std::io::Result<JoinHandle<()>> {
        let (share, dir) = (Arc::clone(self), dir.to_path_buf());
        std::thread::Builder::new().name("fin-ctl-state".into()).spawn(move || {
            // It inherited the loop's SCHED_FIFO and core: file I/O must never compete with it.
            finstack_rt::become_normal_thread();
            let _ = core_affinity::set_for_current(core_affinity::CoreId { id: core });
            let mut written = FollowedSources::default();
            let mut written_live = LiveValues::default();
            loop {
                let stopping = share.stop.load(Ordering::Relaxed);
                let now = share.snapshot();
                if now != written {
                    match now.store(&dir) {
                        Ok(()) => written = now,
                        Err(e) => eprintln!("fin-controller: WARNING: writing {FOLLOWING_FILE} in {}: {e} — a restarted controller could not follow this source", dir.display()),
                    }
                }
                let live = share.live_snapshot();
                if live != written_live {
                    match store_json(&dir, LIVE_FILE, &live) {
                        Ok(()) => written_live = live,
                        Err(e) => eprintln!("fin-controller: WARNING: writing {LIVE_FILE} in {}: {e} — a restarted controller would start from the config's parameters", dir.display()),
                    }
                }
                if stopping {
                    return;
                }
                std::thread::sleep(RECORD_POLL);
            }
        })
    }

    /// Ends the recorder thread after it has written the last change.
    pub fn stop_recording(&self, recorder: JoinHandle<()>) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = recorder.join();
    }
}

/// How often the recorder thread looks for a changed source.
pub const RECORD_POLL: std::time::Duration = std::time::Duration::from_millis(10);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn followed_sources_survive_a_store_and_load() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(FollowedSources::load(dir.path()), None);
        let f = FollowedSources { fins: BTreeMap::from([(0, 2), (3, 1)]) };
        f.store(dir.path()).unwrap();
        assert_eq!(FollowedSources::load(dir.path()), Some(f));
        FollowedSources::finish(dir.path());
        assert_eq!(FollowedSources::load(dir.path()), None);
    }

    #[test]
    fn live_values_are_shared_by_atomics_and_survive_a_store_and_load() {
        let dir = tempfile::tempdir().unwrap();
        let share = RunStateShare::new(&[0, 3]);
        assert_eq!(share.live_snapshot(), LiveValues::default());
        share.set_live(3, LiveParam::K, 60.0);
        share.set_live(3, LiveParam::OffsetMm, -2.5);
        let live = share.live_snapshot();
        store_json(dir.path(), LIVE_FILE, &live).unwrap();
        let back = LiveValues::load(dir.path()).unwrap();
        assert_eq!(back, live);
        let want =
            [ParamChange { param: LiveParam::K, value: 60.0 }, ParamChange { param: LiveParam::OffsetMm, value: -2.5 }];
        assert_eq!(back.of_fin(3), want);
        assert!(back.of_fin(0).is_empty());
        LiveValues::finish(dir.path());
        assert_eq!(LiveValues::load(dir.path()), None);
    }
}
