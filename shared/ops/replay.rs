//! `finstack replay RUN_DIR`: the recording fed back through the controller's own code
//! ([`finstack_model::cycle::FinControl`]) in one process, with no clock and no IPC.
//!
//! For every cycle the controller ran (its telemetry), the replay takes the state sample it
//! used — found in the recorded `state` topic by the telemetry's source, `state_seq` and
//! sample time — and makes the same call the controller made: the live changes recorded on
//! `params` at that cycle, then `begin_cycle`, then `track` on the state's y, or `hold` for a
//! held cycle, with a re-seed where the telemetry marks a source switch and a fresh
//! controller (re-seeded at its first state) where a restarted controller took over. The
//! replayed u is compared with the recorded command, bit for bit. On an unchanged run every
//! difference is exactly 0 — the proof that the recording holds everything the controller
//! depended on. With `--set` the replay starts from other parameters and shows what they
//! would have commanded on the same measurements (open loop: the observer is then fed the
//! recorded command, what went into the plant, so its estimates stay those of the fin).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use finstack_config::Config;
use finstack_data::recording::for_each_recorded;
use finstack_model::cycle::{FinControl, Mode};
use finstack_model::live::{ChangeOrigin, LiveParam, ParamChange};
use finstack_model::reference::Reference;
use finstack_view::plot::{time_series_plot, Panel, Series, TimeSeriesPlot};
use finstack_wire::recording::fin_channel;
use finstack_wire::samples::{command_flags, CommandSample, ParamSample, StateSample, TelemetrySample};

/// Why a replay could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The run directory has no usable `config.toml`.
    #[error("{dir}: {source}")]
    Config {
        /// The run directory.
        dir: PathBuf,
        /// Why.
        source: finstack_config::ConfigError,
    },
    /// The run directory holds no recording (`recording.mcap`).
    #[error("{0}: no recording.mcap (replay needs a finstack run directory)")]
    NoRecording(PathBuf),
    /// A fin has no telemetry in the recording.
    #[error("{dir}: fin {fin} has no telemetry in the recording: nothing to replay")]
    NoTelemetry {
        /// The run directory.
        dir: PathBuf,
        /// The fin.
        fin: u32,
    },
    /// Writing the replay's files failed.
    #[error("writing {path}: {detail}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        detail: String,
    },
}

/// One replayed cycle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReplayedCycle {
    /// Cycle index k.
    pub k: u64,
    /// t_k, s.
    pub t_s: f64,
    /// The measurement used, mm (NaN: held without one).
    pub y_mm: f64,
    /// z_d(t_k) as replayed, mm.
    pub z_d_mm: f64,
    /// The recorded command, V.
    pub u_recorded_v: f64,
    /// The replayed command, V.
    pub u_replayed_v: f64,
    /// ẑ1 used, as replayed, mm.
    pub z1_hat_mm: f64,
    /// ẑ2 used, as replayed, mm/s.
    pub z2_hat: f64,
    /// The recorded command flags.
    pub flags: u32,
}

impl ReplayedCycle {
    /// Whether the replayed u is the recorded one, bit for bit.
    pub fn exact(&self) -> bool {
        self.u_recorded_v.to_bits() == self.u_replayed_v.to_bits()
    }
}

/// One fin's replay, as `replay.json` lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinReplay {
    /// Fin id.
    pub fin: u32,
    /// Cycles replayed (one per cycle the controller ran).
    pub cycles: u64,
    /// Cycles whose replayed u differs from the recorded one.
    pub differing: u64,
    /// max |Δu| over the cycles, V.
    pub max_abs_du_v: f64,
    /// The first cycle that differs, with its inputs.
    pub first_difference: Option<ReplayedCycle>,
    /// Controller instances in the recording (more than one: it was restarted).
    pub controllers: u32,
    /// Live changes applied from the recording.
    pub live_changes: u64,
    /// Tracked cycles whose state is not in the recording (the telemetry's own y was used).
    pub states_missing: u64,
    /// Cycles whose command is not in the recording (compared with the telemetry's u).
    pub commands_missing: u64,
    /// The fin's replay file, relative to the replay directory.
    pub csv: String,
}

/// `replay.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayReport {
    /// The run directory replayed.
    pub run_dir: String,
    /// The `--set` changes replayed with, as `key=value` (empty: the run's own parameters).
    pub set: Vec<String>,
    /// Each fin's replay.
    pub fins: Vec<FinReplay>,
}

impl ReplayReport {
    /// Whether every fin's every cycle was reproduced exactly.
    pub fn exact(&self) -> bool {
        self.fins.iter().all(|f| f.differing == 0)
    }
}

/// One controller instance's part of a fin's recording.
#[derive(Default)]
struct Incarnation {
    telemetry: Vec<TelemetrySample>,
    /// The live changes it applied, by cycle, in the order applied, with their ramps.
    changes: BTreeMap<u64, Vec<(ParamChange, u64, ChangeOrigin)>>,
}

/// What the recording holds for one fin.
#[derive(Default)]
struct FinRecording {
    telemetry: Vec<TelemetrySample>,
    params: Vec<ParamSample>,
    /// (source, seq, sample time) → y.
    states: HashMap<(u32, u64, u64), f64>,
    /// The commands of the cycles run (lockstep stalls' stand-ins left out), in order.
    commands: Vec<CommandSample>,
}

fn read_fin(dir: &Path, fin: u32) -> FinRecording {
    let channels = ["telemetry", "state", "params", "command"].map(|t| fin_channel(fin, t));
    let mut rec = FinRecording::default();
    let mut seen_telemetry = std::collections::HashSet::new();
    let mut seen_params = std::collections::HashSet::new();
    let mut seen_commands = std::collections::HashSet::new();
    for_each_recorded(
        dir,
        |c| channels.iter().any(|x| x == c),
        |m| match m.topic.as_str() {
            "telemetry" => {
                if let Ok(t) = serde_json::from_value::<TelemetrySample>(m.value) {
                    // A restarted logger is handed the last sample again.
                    if seen_telemetry.insert((t.seq, t.publish_ns)) {
                        rec.telemetry.push(t);
                    }
                }
            }
            "state" => {
                if let Ok(s) = serde_json::from_value::<StateSample>(m.value) {
                    rec.states.insert((s.source_id, s.seq, s.sample_time_ns), s.y_mm);
                }
            }
            "params" => {
                if let Ok(p) = serde_json::from_value::<ParamSample>(m.value) {
                    if seen_params.insert((p.seq, p.applied_ns)) {
                        rec.params.push(p);
                    }
                }
            }
            "command" => {
                if let Ok(c) = serde_json::from_value::<CommandSample>(m.value) {
                    if c.flags & command_flags::LOCKSTEP_STALL == 0 && seen_commands.insert((c.seq, c.written_ns)) {
                        rec.commands.push(c);
                    }
                }
            }
            _ => {}
        },
    );
    rec
}

/// Splits a fin's telemetry into controller instances (each restarts its `seq` at 0) and
/// gives each the live changes it applied (by time: a change belongs to the first instance
/// still publishing after it was applied).
fn incarnations(rec: &FinRecording) -> Vec<Incarnation> {
    let mut out: Vec<Incarnation> = Vec::new();
    let mut last_seq = None;
    for t in &rec.telemetry {
        if out.is_empty() || last_seq.is_some_and(|s| t.seq <= s) {
            out.push(Incarnation::default());
        }
        last_seq = Some(t.seq);
        out.last_mut().expect("pushed").telemetry.push(*t);
    }
    let mut params = rec.params.clone();
    params.sort_by_key(|p| (p.applied_ns, p.seq));
    for p in params {
        let Some(param) = LiveParam::from_code(p.param) else { continue };
        let owner = out.iter_mut().find(|i| i.telemetry.last().is_some_and(|t| t.publish_ns >= p.applied_ns));
        if let Some(i) = owner {
            let origin = p.change_origin();
            i.changes.entry(p.k).or_default().push((ParamChange { param, value: p.to }, p.ramp_cycles, origin));
        }
    }
    out
}

/// Replays fin `fin` of the run in `dir` with `cfg` (the run's config, or with `--set` changes
/// made: `open_loop`, the observer then fed the recorded command).
fn replay_fin(
    dir: &Path,
    cfg: &Config,
    fin: u32,
    open_loop: bool,
) -> Result<(FinReplay, Vec<ReplayedCycle>), ReplayError> {
    let rec = read_fin(dir, fin);
    if rec.telemetry.is_empty() {
        return Err(ReplayError::NoTelemetry { dir: dir.to_path_buf(), fin });
    }
    // A command's seq counts every command sent, telemetry's only the cycles run: the two
    // are matched by k, in order (a resumed lockstep controller may run a k again).
    let mut commands_by_k: HashMap<u64, Vec<f64>> = HashMap::new();
    for c in &rec.commands {
        commands_by_k.entry(c.k).or_default().push(c.u_v);
    }
    let incarnations = incarnations(&rec);
    let mut cycles = Vec::with_capacity(rec.telemetry.len());
    let (mut states_missing, mut commands_missing, mut live_changes) = (0, 0, 0);
    let mut used_commands: HashMap<u64, usize> = HashMap::new();
    for (n, inc) in incarnations.iter().enumerate() {
        let mut control = FinControl::new(
            &cfg.controller.gains(),
            Reference::from(&cfg.fin_reference(fin)),
            cfg.loop_.period_s,
            cfg.ramp_cycles(),
        );
        if n > 0 {
            // A restarted controller resumes re-seeding at its first fresh state.
            control.set_mode(Mode::Reseed);
        }
        for t in &inc.telemetry {
            for &(change, ramp_cycles, origin) in inc.changes.get(&t.k).into_iter().flatten() {
                live_changes += 1;
                control.apply_recorded(t.k, change, ramp_cycles, origin);
            }
            control.begin_cycle(t.k, |_| {});
            if t.flags & command_flags::SOURCE_SWITCH != 0 {
                control.set_mode(Mode::Reseed);
            }
            let nth = used_commands.entry(t.k).or_insert(0);
            let recorded = match commands_by_k.get(&t.k).and_then(|v| v.get(*nth)) {
                Some(&u) => {
                    *nth += 1;
                    u
                }
                None => {
                    commands_missing += 1;
                    t.u_v
                }
            };
            let row = if t.flags & command_flags::HOLD != 0 {
                control.hold(t.k, t.y_mm)
            } else {
                let y = match rec.states.get(&(t.state_source_id, t.state_seq, t.state_sample_ns)) {
                    Some(&y) => y,
                    None => {
                        states_missing += 1;
                        t.y_mm
                    }
                };
                // Open loop (other parameters): the observer sees what went into the plant.
                control.track_applying(t.k, y, open_loop.then_some(recorded))
            };
            cycles.push(ReplayedCycle {
                k: t.k,
                t_s: row.t_s,
                y_mm: row.y_mm,
                z_d_mm: row.z_d_mm,
                u_recorded_v: recorded,
                u_replayed_v: row.u_v,
                z1_hat_mm: row.z1_hat_mm,
                z2_hat: row.z2_hat,
                flags: t.flags,
            });
        }
    }
    let differing = cycles.iter().filter(|c| !c.exact()).count() as u64;
    let max_abs_du_v = cycles.iter().map(|c| (c.u_replayed_v - c.u_recorded_v).abs()).fold(0.0, f64::max);
    let csv = if cfg.is_multi_fin() { format!("fins/{fin}/replay.csv") } else { "replay.csv".to_string() };
    let report = FinReplay {
        fin,
        cycles: cycles.len() as u64,
        differing,
        max_abs_du_v,
        first_difference: cycles.iter().find(|c| !c.exact()).copied(),
        controllers: incarnations.len() as u32,
        live_changes,
        states_missing,
        commands_missing,
        csv,
    };
    Ok((report, cycles))
}

fn write_err(path: &Path) -> impl Fn(String) -> ReplayError + '_ {
    move |detail| ReplayError::Write { path: path.to_path_buf(), detail }
}

fn write_csv(path: &Path, cycles: &[ReplayedCycle]) -> Result<(), ReplayError> {
    use std::io::Write;
    let err = write_err(path);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| err(e.to_string()))?;
    }
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(|e| err(e.to_string()))?);
    writeln!(w, "k,t_s,z_mm,z_d_mm,u_recorded_v,u_replayed_v,du_v,flags").map_err(|e| err(e.to_string()))?;
    for c in cycles {
        writeln!(
            w,
            "{},{},{},{},{},{},{},{}",
            c.k,
            c.t_s,
            c.y_mm,
            c.z_d_mm,
            c.u_recorded_v,
            c.u_replayed_v,
            c.u_replayed_v - c.u_recorded_v,
            c.flags
        )
        .map_err(|e| err(e.to_string()))?;
    }
    w.flush().map_err(|e| err(e.to_string()))
}

fn write_figure(out: &Path, fin: u32, multi: bool, cycles: &[ReplayedCycle]) -> Result<(), ReplayError> {
    let stem = if multi { format!("u-fin{fin}") } else { "u".to_string() };
    let (svg, png) = (out.join(format!("{stem}.svg")), out.join(format!("{stem}.png")));
    let t: Vec<f64> = cycles.iter().map(|c| c.t_s).collect();
    let recorded: Vec<f64> = cycles.iter().map(|c| c.u_recorded_v).collect();
    let replayed: Vec<f64> = cycles.iter().map(|c| c.u_replayed_v).collect();
    let du: Vec<f64> = cycles.iter().map(|c| c.u_replayed_v - c.u_recorded_v).collect();
    let title = format!("fin {fin}: recorded and replayed command");
    let plot = TimeSeriesPlot {
        title: &title,
        x_label: "t (s)",
        x: &t,
        panels: vec![
            Panel {
                y_label: "u (V)",
                series: vec![Series { label: "recorded", y: &recorded }, Series { label: "replayed", y: &replayed }],
                ref_lines: Vec::new(),
            },
            Panel {
                y_label: "Δu = replayed − recorded (V)",
                series: vec![Series { label: "Δu", y: &du }],
                ref_lines: Vec::new(),
            },
        ],
    };
    time_series_plot(&plot, &svg, &png).map_err(|e| write_err(&svg)(e.to_string()))
}

/// Replays every fin of the run in `run_dir`, with `set` changes made to its config first
/// (empty: as it ran), and writes `out` (default `<run_dir>/replay/`): `replay.json`, each
/// fin's `replay.csv` and a figure of recorded and replayed u and their difference.
pub fn replay(run_dir: &Path, set: &[ParamChange], out: Option<&Path>) -> Result<ReplayReport, ReplayError> {
    let config_err = |source| ReplayError::Config { dir: run_dir.to_path_buf(), source };
    let cfg = Config::load(Some(&run_dir.join("config.toml"))).map_err(config_err)?;
    let cfg = cfg.with_live_changes(set).map_err(config_err)?;
    // One recording for the run, or one per fin (`--per-fin-processes`: `fins/<id>/`).
    let recording_dir = |fin: u32| {
        let per_fin = finstack_data::summary::fin_dir(run_dir, fin);
        if run_dir.join("recording.mcap").is_file() || !per_fin.join("recording.mcap").is_file() {
            run_dir.to_path_buf()
        } else {
            per_fin
        }
    };
    for fin in cfg.fin_ids() {
        if !recording_dir(fin).join("recording.mcap").is_file() {
            return Err(ReplayError::NoRecording(run_dir.to_path_buf()));
        }
    }
    let out = out.map_or_else(|| run_dir.join("replay"), Path::to_path_buf);
    std::fs::create_dir_all(&out).map_err(|e| write_err(&out)(e.to_string()))?;
    let mut fins = Vec::new();
    for fin in cfg.fin_ids() {
        let (report, cycles) = replay_fin(&recording_dir(fin), &cfg, fin, !set.is_empty())?;
        write_csv(&out.join(&report.csv), &cycles)?;
        write_figure(&out, fin, cfg.is_multi_fin(), &cycles)?;
        fins.push(report);
    }
    let report = ReplayReport {
        run_dir: run_dir.display().to_string(),
        set: set.iter().map(|c| format!("{}={}", c.param, c.value)).collect(),
        fins,
    };
    let path = out.join("replay.json");
    let text = serde_json::to_string_pretty(&report).expect("the report serialises");
    std::fs::write(&path, text + "\n").map_err(|e| write_err(&path)(e.to_string()))?;
    Ok(report)
}
