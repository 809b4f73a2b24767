//! Reading a run directory: whatever of `config.toml`, `trajectory*.csv`, `summary.json`,
//! `bench.json`, `*.hgrm` and `recording*.mcap` is there.

use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{parse_err, read_text, ReportError, MEASURE_ORDER};
use finstack_config::Config;
use finstack_data::summary::RunSummary;
use finstack_data::trajectory::read_trajectory;
use finstack_model::cycle::TrajectoryRow;
use finstack_rt::latency::{parse_hgrm, Hgrm};
use finstack_wire::samples::{command_flags, TelemetrySample};

/// The `response` of one cycle, from the telemetry of `recording.mcap`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct CycleResponse {
    pub(super) k: u64,
    pub(super) response_us: f64,
    pub(super) miss: bool,
}

/// The fields of a telemetry message the report needs (the rest is ignored).
#[derive(Deserialize)]
struct TelemetryTiming {
    k: u64,
    release_ns: u64,
    publish_ns: u64,
    flags: u32,
}

/// What the report takes from `config.toml`.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct ConfigFacts {
    pub(super) name: String,
    /// `[loop] period_s`, s.
    pub(super) period_s: f64,
    /// `[loop] deadline_s` (default: the period), s.
    pub(super) deadline_s: f64,
    /// `[loop] duration_s`, s.
    pub(super) duration_s: f64,
    /// `[controller] u_max_v`, V.
    pub(super) u_max_v: f64,
    /// `[reference] kind = "steps"`.
    pub(super) steps: bool,
    /// `[controller] discretization`.
    pub(super) discretization: String,
    /// `[fins] phase_step_rad`: the travelling wave's phase lag from one fin to the next, rad.
    pub(super) phase_step_rad: f64,
}

impl ConfigFacts {
    fn of(c: &Config) -> Self {
        Self {
            name: c.name.clone(),
            period_s: c.loop_.period_s,
            deadline_s: c.loop_.deadline_s(),
            duration_s: c.loop_.duration_s,
            u_max_v: c.controller.u_max_v,
            steps: matches!(c.reference, finstack_config::ReferenceConfig::Steps { .. }),
            discretization: format!("{:?}", c.controller.discretization).to_lowercase(),
            phase_step_rad: c.fins.phase_step_rad,
        }
    }

    /// The same facts from a config this version cannot load (e.g. one written by a newer
    /// finstack with fields this one does not know), read field by field; absent fields take
    /// `Config::default()`'s values. `None` if the text is not TOML at all.
    fn from_raw(text: &str) -> Option<Self> {
        let v: toml::Value = toml::from_str(text).ok()?;
        let d = Self::of(&Config::default());
        let get = |sec: &str, key: &str| v.get(sec)?.get(key).cloned();
        let num = |sec: &str, key: &str| {
            let x = get(sec, key)?;
            x.as_float().or_else(|| x.as_integer().map(|i| i as f64))
        };
        let text_of = |sec: &str, key: &str| get(sec, key)?.as_str().map(String::from);
        let period_s = num("loop", "period_s").unwrap_or(d.period_s);
        Some(Self {
            name: v.get("name").and_then(|n| n.as_str()).map_or(d.name, String::from),
            period_s,
            deadline_s: num("loop", "deadline_s").unwrap_or(period_s),
            duration_s: num("loop", "duration_s").unwrap_or(d.duration_s),
            u_max_v: num("controller", "u_max_v").unwrap_or(d.u_max_v),
            steps: text_of("reference", "kind").is_some_and(|k| k == "steps"),
            discretization: text_of("controller", "discretization").unwrap_or(d.discretization),
            phase_step_rad: num("fins", "phase_step_rad").unwrap_or(d.phase_step_rad),
        })
    }
}

/// Reads `config.toml`: with [`Config::from_toml_str`], else field by field with a note.
fn read_config(path: &Path) -> Result<(ConfigFacts, Option<String>), ReportError> {
    let text = read_text(path)?;
    match Config::from_toml_str(&text) {
        Ok(c) => Ok((ConfigFacts::of(&c), None)),
        Err(e) => {
            let note =
                format!("config.toml does not load in this finstack ({e}); its settings were read field by field.");
            ConfigFacts::from_raw(&text).map(|f| (f, Some(note))).ok_or_else(|| parse_err(path, e))
        }
    }
}

/// One fin of a several-fin run directory: `fins/<id>/trajectory.csv` (and its segments).
pub(super) struct FinTrajectory {
    pub(super) id: u32,
    pub(super) rows: Vec<TrajectoryRow>,
}

/// Everything found in a run directory; `None` / empty for what is absent.
pub(super) struct RunData {
    pub(super) dir: PathBuf,
    pub(super) name: String,
    pub(super) config: Option<ConfigFacts>,
    /// `trajectory.csv`; in a several-fin directory, the rows of [`RunData::focus_fin`].
    pub(super) trajectory: Option<Vec<TrajectoryRow>>,
    /// A several-fin directory: every fin's trajectory, in fin order (empty for one fin).
    pub(super) fins: Vec<FinTrajectory>,
    /// A several-fin directory: the fin whose rows are `trajectory` (the paper's figures):
    /// the one with the largest max |r| after 1 s in `summary.json`, else the first.
    pub(super) focus_fin: Option<u32>,
    pub(super) summary: Option<RunSummary>,
    pub(super) hgrms: Vec<(String, Hgrm)>,
    /// Telemetry topic → cycles, from `recording.mcap`.
    pub(super) telemetry: BTreeMap<String, Vec<CycleResponse>>,
    pub(super) bench: Option<serde_json::Value>,
    /// What the page should say about missing inputs.
    pub(super) notes: Vec<String>,
}

impl RunData {
    pub(super) fn load(dir: &Path) -> Result<Self, ReportError> {
        if !dir.is_dir() {
            return Err(ReportError::NotADirectory { path: dir.to_path_buf() });
        }
        let mut notes = Vec::new();
        let config = optional(dir, "config.toml", read_config)?.map(|(facts, note)| {
            notes.extend(note);
            facts
        });
        let mut trajectory = read_trajectory_segments(dir)?;
        let summary = optional(dir, "summary.json", |p| RunSummary::read(p).map_err(|e| parse_err(p, e)))?;
        let fins = read_fins(dir, summary.as_ref())?;
        let focus_fin = focus_fin(&fins, summary.as_ref());
        if trajectory.is_none() {
            trajectory = focus_fin.and_then(|id| fins.iter().find(|f| f.id == id)).map(|f| f.rows.clone());
        }
        let bench: Option<serde_json::Value> =
            optional(dir, "bench.json", |p| serde_json::from_str(&read_text(p)?).map_err(|e| parse_err(p, e)))?;
        let mut telemetry: BTreeMap<String, Vec<CycleResponse>> = BTreeMap::new();
        for path in finstack_data::recording::recording_segments(dir) {
            for (topic, cycles) in read_telemetry(&path)? {
                telemetry.entry(topic).or_default().extend(cycles);
            }
        }
        for cycles in telemetry.values_mut() {
            cycles.sort_by_key(|c| c.k);
            cycles.dedup_by_key(|c| c.k);
        }
        let hgrms = read_hgrms(dir)?;
        if trajectory.is_none() && hgrms.is_empty() {
            return Err(ReportError::NothingToReport { dir: dir.to_path_buf() });
        }
        if trajectory.is_some() && config.is_none() {
            notes.push("config.toml is absent: the command figure has no saturation limits.".into());
        }
        if dir.join("recording.mcap").is_file() && telemetry.is_empty() {
            notes.push("recording.mcap holds no telemetry: no per-cycle response timeline.".into());
        }
        let name = summary
            .as_ref()
            .map(|s| s.name.clone())
            .or_else(|| config.as_ref().map(|c| c.name.clone()))
            .or_else(|| bench.as_ref().and_then(|b| b.get("config")?.as_str().map(String::from)))
            .unwrap_or_else(|| dir.file_name().map_or("run".into(), |n| n.to_string_lossy().into_owned()));
        Ok(Self {
            dir: dir.to_path_buf(),
            name,
            config,
            trajectory,
            fins,
            focus_fin,
            summary,
            hgrms,
            telemetry,
            bench,
            notes,
        })
    }

    /// True for a step reference (Figs. 11–12), false for a sine (Figs. 9–10).
    pub(super) fn is_step(&self) -> bool {
        if let Some(cfg) = &self.config {
            return cfg.steps;
        }
        self.summary.as_ref().is_some_and(|s| !s.tracking.steps.is_empty())
    }

    /// The deadline, µs: from `summary.json`, else `bench.json`, else `config.toml`.
    pub(super) fn deadline_us(&self) -> Option<f64> {
        let from_summary = self.summary.as_ref().and_then(|s| s.deadline.as_ref()).map(|d| d.deadline_ns);
        let from_bench = || self.bench.as_ref()?.get("deadline_ns")?.as_u64();
        let from_config = || self.config.as_ref().map(|c| (c.deadline_s * 1e9).round() as u64);
        from_summary.or_else(from_bench).or_else(from_config).map(|ns| ns as f64 / 1000.0)
    }
}

/// `trajectory.csv` of `dir` plus the segments of restarted loggers (`trajectory.1.csv`, …),
/// one row per cycle; `None` when there is no `trajectory.csv`.
fn read_trajectory_segments(dir: &Path) -> Result<Option<Vec<TrajectoryRow>>, ReportError> {
    let mut trajectory: Option<Vec<TrajectoryRow>> = None;
    for n in 0.. {
        let name = finstack_data::recording::segment_file("trajectory", "csv", n);
        let Some(rows) = optional(dir, &name, |p| {
            let file = std::fs::File::open(p).map_err(|source| ReportError::Read { path: p.to_path_buf(), source })?;
            read_trajectory(BufReader::new(file)).map_err(|e| parse_err(p, e))
        })?
        else {
            break;
        };
        trajectory.get_or_insert_with(Vec::new).extend(rows);
    }
    if let Some(rows) = &mut trajectory {
        rows.sort_by_key(|r| r.k);
        rows.dedup_by_key(|r| r.k);
    }
    Ok(trajectory)
}

/// The fins of a several-fin directory, in fin order: those `summary.json` lists (its
/// `fins[].trajectory`), else every `fins/<id>/` holding a `trajectory.csv`. A fin listed
/// in the summary whose trajectory is missing is an error naming the file.
fn read_fins(dir: &Path, summary: Option<&RunSummary>) -> Result<Vec<FinTrajectory>, ReportError> {
    let listed: Vec<(u32, PathBuf)> = match summary.filter(|s| !s.fins.is_empty()) {
        Some(s) => s.fins.iter().map(|f| (f.id, dir.join(&f.trajectory))).collect(),
        None => {
            let fins_dir = dir.join("fins");
            let Ok(rd) = std::fs::read_dir(&fins_dir) else { return Ok(Vec::new()) };
            let mut found = Vec::new();
            for entry in rd {
                let entry = entry.map_err(|source| ReportError::Read { path: fins_dir.clone(), source })?;
                let id = entry.file_name().to_str().and_then(|n| n.parse::<u32>().ok());
                let path = entry.path().join("trajectory.csv");
                if let (Some(id), true) = (id, path.is_file()) {
                    found.push((id, path));
                }
            }
            found
        }
    };
    let mut fins = Vec::with_capacity(listed.len());
    for (id, path) in listed {
        let fin_dir = path.parent().unwrap_or(dir);
        let rows = read_trajectory_segments(fin_dir)?.ok_or_else(|| ReportError::Read {
            path: path.clone(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "summary.json lists it, but it is absent"),
        })?;
        fins.push(FinTrajectory { id, rows });
    }
    fins.sort_by_key(|f| f.id);
    Ok(fins)
}

/// The fin the paper's figures show in a several-fin directory: the largest max |r| after
/// 1 s of `summary.json` (the fin behind its top-level `tracking`), else the first fin.
fn focus_fin(fins: &[FinTrajectory], summary: Option<&RunSummary>) -> Option<u32> {
    let worst = summary.and_then(|s| {
        s.fins
            .iter()
            .filter(|f| fins.iter().any(|t| t.id == f.id))
            .max_by(|a, b| a.tracking.max_abs_error_after_1s_mm.total_cmp(&b.tracking.max_abs_error_after_1s_mm))
            .map(|f| f.id)
    });
    worst.or_else(|| fins.first().map(|f| f.id))
}

/// `f(dir/name)` if that file exists, else `None`.
fn optional<T>(
    dir: &Path,
    name: &str,
    f: impl FnOnce(&Path) -> Result<T, ReportError>,
) -> Result<Option<T>, ReportError> {
    let p = dir.join(name);
    if p.is_file() {
        f(&p).map(Some)
    } else {
        Ok(None)
    }
}

/// Every `*.hgrm` in `dir`, known measures first (see [`MEASURE_ORDER`]).
fn read_hgrms(dir: &Path) -> Result<Vec<(String, Hgrm)>, ReportError> {
    let rd = std::fs::read_dir(dir).map_err(|source| ReportError::Read { path: dir.to_path_buf(), source })?;
    let mut found = Vec::new();
    for entry in rd {
        let path = entry.map_err(|source| ReportError::Read { path: dir.to_path_buf(), source })?.path();
        if path.extension().is_some_and(|e| e == "hgrm") && path.is_file() {
            let stem = path.file_stem().map_or(String::new(), |s| s.to_string_lossy().into_owned());
            let h = parse_hgrm(&read_text(&path)?).map_err(|e| parse_err(&path, e))?;
            found.push((stem, h));
        }
    }
    let rank = |name: &str| MEASURE_ORDER.iter().position(|m| *m == name).unwrap_or(MEASURE_ORDER.len());
    found.sort_by(|a, b| (rank(&a.0), &a.0).cmp(&(rank(&b.0), &b.0)));
    Ok(found)
}

/// The `response` of every cycle of every `/fin/<id>/telemetry` channel of an MCAP file.
fn read_telemetry(path: &Path) -> Result<BTreeMap<String, Vec<CycleResponse>>, ReportError> {
    let file = std::fs::File::open(path).map_err(|source| ReportError::Read { path: path.to_path_buf(), source })?;
    let mut out: BTreeMap<String, Vec<CycleResponse>> = BTreeMap::new();
    // Streamed, one chunk in memory at a time; a file cut short in the middle of a write is
    // read up to the last complete record.
    let reader = mcap::io::MessageReader::new(std::io::BufReader::with_capacity(1 << 20, file));
    for (i, msg) in reader.enumerate() {
        let msg = match msg {
            Ok(m) => m,
            Err(e) if i == 0 => return Err(parse_err(path, e)),
            Err(_) => break,
        };
        if !msg.channel.topic.ends_with("/telemetry") {
            continue;
        }
        let bad = |e: String| parse_err(path, format!("{} message {}: {e}", msg.channel.topic, msg.sequence));
        let t: TelemetryTiming = match msg.channel.message_encoding.as_str() {
            "json" => serde_json::from_slice(&msg.data).map_err(|e| bad(e.to_string()))?,
            "cdr" => finstack_wire::encoding::decode::<TelemetrySample>(&msg.data, "cdr")
                .map(|t| TelemetryTiming { k: t.k, release_ns: t.release_ns, publish_ns: t.publish_ns, flags: t.flags })
                .map_err(|e| bad(e.to_string()))?,
            _ => continue,
        };
        out.entry(msg.channel.topic.clone()).or_default().push(CycleResponse {
            k: t.k,
            response_us: t.publish_ns.saturating_sub(t.release_ns) as f64 / 1000.0,
            miss: t.flags & command_flags::DEADLINE_MISS != 0,
        });
    }
    for cycles in out.values_mut() {
        cycles.sort_by_key(|c| c.k);
    }
    Ok(out)
}
