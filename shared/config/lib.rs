//! The run configuration: one TOML file drives every process (DESIGN.md §6).
//!
//! Every field has a default in [`Config::default`], which is the paper's first
//! simulation (Table 1, the 0.2 Hz 70 mm sine) deployed on a two-core machine; the same
//! values, each documented with its unit, are in `config/default.toml`, which is embedded in
//! the binaries as [`DEFAULT_TOML`]. Unknown fields are rejected.
//!
//! ```
//! use finstack_config::Config;
//! let cfg = Config::from_toml_str("[loop]\nperiod_s = 0.01\nduration_s = 2.0\n").unwrap();
//! assert_eq!(cfg.loop_.deadline_s(), 0.01); // defaults to the period
//! ```
//!
//! [`Config::validate`] collects *every* broken rule, each naming the field, the value and
//! the rule, e.g. `controller.alpha = 1.5: must satisfy 0 < alpha < 1`.

use std::path::Path;

use serde::{Deserialize, Serialize};

mod error;
mod hardware;
mod live;
mod reference_file;
mod sections;
mod validate;
mod validator;

pub use error::{ConfigError, FieldError};
pub use finstack_model::params::{AdrcGains, Discretization, FinParams, FnSpec, Wave, STEP_TIME_EPS_S};
use finstack_model::reference::Reference;
pub use finstack_model::reference_table::Interpolation;
use finstack_model::sim::SimSetup;
pub use hardware::{
    AnalogRange, DeviceMap, FinChannels, HardwareBackend, HardwareConfig, HardwareFinConfig, OmronFinsConfig,
    HARDWARE_WAKE_MARGIN_NS, OMRON_CHANNELS_PER_UNIT, OMRON_MAX_UNIT,
};
pub use live::{parse_assignment, ScheduleEntry};
pub use reference_file::{ReferenceTable, TableColumns};
pub use sections::{
    ControllerConfig, FinConfig, FinsConfig, IpcConfig, LoopConfig, PlantConfig, PlantMode, RecordingConfig,
    RecordingEncoding, ReferenceConfig, RtConfig, SentinelConfig, TraceConfig, ValveConfig, MAX_FINS,
};
use validator::Validator;

/// `config/default.toml`, compiled into every binary.
pub const DEFAULT_TOML: &str = include_str!("../../config/default.toml");

/// Shortest period the stack serves, s: the valve driver's watchdog wakes at most every
/// 100 µs, and a faster loop would spend its cycle in wake-ups.
pub const MIN_PERIOD_S: f64 = 1e-4;
/// Longest run, s (one day): a run's recording grows with its length, so a typo must not
/// fill the disk.
pub const MAX_DURATION_S: f64 = 86_400.0;
/// Longest `[ipc] prefix`: iceoryx2 builds its file names from the prefix, the service name
/// and a hash, and a file name has at most 255 bytes.
pub const MAX_PREFIX_LEN: usize = 32;

/// The whole configuration of one fin's stack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Run name; the run directory defaults to `runs/<name>`.
    pub name: String,
    /// Loop timing.
    #[serde(rename = "loop")]
    pub loop_: LoopConfig,
    /// The desired output z_d(t).
    pub reference: ReferenceConfig,
    /// ESO + NLEF gains (paper eqs. 9, 20, 21).
    pub controller: ControllerConfig,
    /// The fin model (paper eqs. 1–5) and the plant-emulator process.
    pub plant: PlantConfig,
    /// The valve-driver process.
    pub valve: ValveConfig,
    /// Which fin this stack drives (the first, when it drives several).
    pub fin: FinConfig,
    /// How many fins, and the travelling wave along them.
    pub fins: FinsConfig,
    /// iceoryx2 isolation.
    pub ipc: IpcConfig,
    /// Cores and scheduling of the processes.
    pub rt: RtConfig,
    /// The per-core stall sentinels that attribute each deadline miss.
    pub sentinel: SentinelConfig,
    /// The kernel trace of each miss.
    pub trace: TraceConfig,
    /// How the logger writes the recording.
    pub recording: RecordingConfig,
    /// The hardware driver (`fin-hw`) and its device.
    pub hardware: HardwareConfig,
    /// Live-parameter changes at fixed times (`[[schedule]]`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub schedule: Vec<ScheduleEntry>,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            name: "default".into(),
            loop_: LoopConfig::default(),
            reference: ReferenceConfig::default(),
            controller: ControllerConfig::default(),
            plant: PlantConfig::default(),
            valve: ValveConfig::default(),
            fin: FinConfig::default(),
            fins: FinsConfig::default(),
            ipc: IpcConfig::default(),
            rt: RtConfig::default(),
            sentinel: SentinelConfig::default(),
            trace: TraceConfig::default(),
            recording: RecordingConfig::default(),
            hardware: HardwareConfig::default(),
            schedule: Vec::new(),
        }
    }
}

impl Config {
    /// Parses TOML (without validating the values).
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        Self::parse_named(text, "<string>")
    }

    fn parse_named(text: &str, origin: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.message().trim().to_string() + &span_hint(text, e.span()),
        })
    }

    /// The embedded `config/default.toml`.
    pub fn embedded_default() -> Self {
        Self::parse_named(DEFAULT_TOML, "config/default.toml").expect("config/default.toml parses")
    }

    /// Reads, parses and validates a config file, or the embedded default when `path` is
    /// `None`. A reference file (`[reference] kind = "file"`) is read too, relative to the
    /// config file's directory (to the working directory for the embedded default).
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        Self::load_with(path, |_| {})
    }

    /// Like [`Config::load`], applying command-line overrides (`--ipc-prefix`, `--fin`)
    /// before validating, so that an override breaks a rule as loudly as the file would.
    pub fn load_with(path: Option<&Path>, overrides: impl FnOnce(&mut Config)) -> Result<Self, ConfigError> {
        let mut cfg = match path {
            None => Self::embedded_default(),
            Some(p) => {
                let text =
                    std::fs::read_to_string(p).map_err(|source| ConfigError::Read { path: p.to_path_buf(), source })?;
                Self::parse_named(&text, &p.display().to_string())?
            }
        };
        overrides(&mut cfg);
        let mut v = Validator::default();
        cfg.read_reference_into(path.and_then(Path::parent).unwrap_or(Path::new("")), &mut v);
        cfg.check_into(&mut v);
        v.into_result()?;
        Ok(cfg)
    }

    /// Reads a reference file's rows (`[reference] kind = "file"`; nothing for the other
    /// kinds), its path relative to `base_dir` unless absolute. The path becomes absolute, so
    /// that [`Config::to_toml_string`] names the same file wherever it is read. [`Config::load`]
    /// does this; a config parsed from a string needs it before [`Config::validate`].
    pub fn read_reference_file(&mut self, base_dir: &Path) -> Result<(), ConfigError> {
        let mut v = Validator::default();
        self.read_reference_into(base_dir, &mut v);
        v.into_result()
    }

    fn read_reference_into(&mut self, base_dir: &Path, v: &mut Validator) {
        if let ReferenceConfig::File { path, table, .. } = &mut self.reference {
            let joined = base_dir.join(&*path);
            *path = std::path::absolute(&joined).unwrap_or(joined);
            *table = reference_file::read(path, v).map(std::sync::Arc::new);
        }
    }

    /// The fins this stack drives: `fin.id .. fin.id + fins.count`.
    pub fn fin_ids(&self) -> Vec<u32> {
        (self.fin.id..self.fin.id.saturating_add(self.fins.count)).collect()
    }

    /// Whether the stack drives more than one fin (its run directory then has `fins/<id>/`).
    pub fn is_multi_fin(&self) -> bool {
        self.fins.count > 1
    }

    /// The config of fin `id` alone (`[fin] id = id`, `[fins] count = 1`): what a per-fin
    /// process (`--fin <id>`) runs on. The wave is not in it: it follows from the id
    /// ([`Config::fin_reference`], [`Config::fin_plant`]).
    pub fn for_fin(&self, id: u32) -> Config {
        let mut cfg = self.clone();
        cfg.fin.id = id;
        cfg.fins.count = 1;
        cfg
    }

    /// Fin `id`'s reference: the sine's phase less `id · phase_step_rad` (the travelling
    /// wave); a step reference is the same for every fin. Fin 0 tracks `[reference]` itself.
    /// A reference file gives fin `id` its `fin_<id>` column, or the `z_mm` column to every
    /// fin; `phase_step_rad` does not apply to a file (a per-fin file holds its own wave). A
    /// chirp is every fin's, its sweep the run's length unless `sweep_s` says otherwise.
    ///
    /// ```
    /// use finstack_config::{Config, ReferenceConfig};
    /// let mut cfg = Config::default();
    /// cfg.fins.phase_step_rad = 0.25;
    /// let ReferenceConfig::Sine { phase_rad, .. } = cfg.fin_reference(3) else { unreachable!() };
    /// assert_eq!(phase_rad, -0.75);
    /// assert_eq!(cfg.fin_reference(0), cfg.reference);
    /// ```
    pub fn fin_reference(&self, id: u32) -> ReferenceConfig {
        let mut r = self.reference.clone();
        match &mut r {
            ReferenceConfig::Sine { phase_rad, .. } => *phase_rad -= f64::from(id) * self.fins.phase_step_rad,
            ReferenceConfig::File { table: Some(table), .. } if matches!(table.columns, TableColumns::PerFin(_)) => {
                *table = std::sync::Arc::new(table.for_fin(id));
            }
            ReferenceConfig::Chirp { sweep_s, .. } => {
                sweep_s.get_or_insert(self.loop_.duration_s);
            }
            ReferenceConfig::Steps { .. } | ReferenceConfig::File { .. } => {}
        }
        r
    }

    /// Fin `id`'s plant model: `[plant]` with the noise seed plus `id`, so that each fin's
    /// sensor has noise of its own (fin 0's is `[plant]` itself).
    pub fn fin_plant(&self, id: u32) -> PlantConfig {
        let mut p = self.plant.clone();
        p.seed = p.seed.wrapping_add(u64::from(id));
        p
    }

    /// How many cycles a ramping live change takes: `controller.ramp_s` in periods, at least 1.
    pub fn ramp_cycles(&self) -> u64 {
        ((self.controller.ramp_s / self.loop_.period_s).round() as u64).max(1)
    }

    /// Fin `id`'s `[[schedule]]` as `(k, change)`, k the first cycle at or after each `t_s`.
    pub fn fin_schedule(&self, id: u32) -> Vec<(u64, finstack_model::live::ParamChange)> {
        live::for_fin(&self.schedule, id, self.loop_.period_s)
    }

    /// What `finstack sim` runs for fin `id`: its reference, the gains, its plant.
    pub fn sim_setup(&self, id: u32) -> SimSetup {
        SimSetup {
            period_s: self.loop_.period_s,
            last_k: self.loop_.last_k(),
            reference: Reference::from(&self.fin_reference(id)),
            gains: self.controller.gains(),
            plant: self.fin_plant(id).params(),
            valve_max_v: self.valve.max_v,
            ramp_cycles: self.ramp_cycles(),
            schedule: self.fin_schedule(id),
        }
    }

    /// Serialises back to TOML (what a run directory records as `config.toml`).
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }
}

/// Turns a byte span into ` (line N)` for parse errors.
fn span_hint(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    match span {
        Some(r) if r.start <= text.len() => {
            format!(" (line {})", text[..r.start].matches('\n').count() + 1)
        }
        _ => String::new(),
    }
}
