//! The config's sections, `[loop]` to `[sentinel]`, each with its defaults (`[hardware]` is
//! [`crate::hardware`]).

use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use finstack_model::params::{AdrcGains, Discretization, FinParams, FnSpec};
use finstack_model::reference::{Chirp, Reference};
use finstack_model::reference_table::{Interpolation, Table};

use crate::reference_file::ReferenceTable;

/// `[loop]`: the controller's period and run length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    /// Sampling period h in seconds (paper: 0.01 s).
    pub period_s: f64,
    /// Run length in seconds; cycles k = 0..=round(duration_s / period_s).
    pub duration_s: f64,
    /// Deadline for `response` and `actuation`, seconds after each release; defaults to
    /// `period_s`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deadline_s: Option<f64>,
}

impl LoopConfig {
    /// The deadline in seconds (`deadline_s`, or `period_s` when unset).
    pub fn deadline_s(&self) -> f64 {
        self.deadline_s.unwrap_or(self.period_s)
    }

    /// Index of the last cycle: `round(duration_s / period_s)`; the run has `last_k() + 1`
    /// cycles.
    pub fn last_k(&self) -> u64 {
        (self.duration_s / self.period_s).round() as u64
    }

    /// Number of cycles in a full run, `last_k() + 1`.
    pub fn cycles(&self) -> u64 {
        self.last_k() + 1
    }

    /// The period in integer nanoseconds (rounded), as the real-time loop uses it.
    pub fn period_ns(&self) -> u64 {
        (self.period_s * 1e9).round() as u64
    }

    /// The deadline in integer nanoseconds (rounded).
    pub fn deadline_ns(&self) -> u64 {
        (self.deadline_s() * 1e9).round() as u64
    }
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self { period_s: 0.01, duration_s: 10.0, deadline_s: None }
    }
}

/// `[reference]`: the desired output z_d(t) in millimetres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum ReferenceConfig {
    /// z_d(t) = offset_mm + amplitude_mm · sin(2π · frequency_hz · t + phase_rad).
    Sine {
        /// Amplitude in mm.
        amplitude_mm: f64,
        /// Frequency in Hz.
        frequency_hz: f64,
        /// Phase in radians.
        #[serde(default)]
        phase_rad: f64,
        /// Offset in mm.
        #[serde(default)]
        offset_mm: f64,
    },
    /// Piecewise-constant z_d: `[[t_s, z_mm], ...]`, the first at t = 0.
    Steps {
        /// `[t_s, z_mm]` pairs, strictly increasing in time.
        steps: Vec<[f64; 2]>,
    },
    /// An identification sweep (docs/identify.md): z_d(t) = offset_mm + amplitude_mm · w(t) ·
    /// sin φ(t), φ sweeping linearly from f0_hz to f1_hz over sweep_s, w a fade-in from zero
    /// with zero slope (`finstack_model::reference::Chirp`). Every fin tracks the same sweep.
    Chirp {
        /// Amplitude in mm.
        amplitude_mm: f64,
        /// The first frequency, Hz.
        f0_hz: f64,
        /// The last frequency, Hz.
        f1_hz: f64,
        /// Offset in mm.
        #[serde(default)]
        offset_mm: f64,
        /// The sweep's length in seconds; absent, the run's `loop.duration_s`
        /// ([`crate::Config::fin_reference`] fills it in).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        sweep_s: Option<f64>,
    },
    /// Rows of a CSV file (`t_s` and `z_mm` or one `fin_<id>` per fin; docs/references.md),
    /// read when the config is loaded.
    File {
        /// The CSV file; a relative path is relative to the config file's directory. Loading
        /// makes it absolute, so that the run directory's `config.toml` names the same file
        /// for every process.
        path: PathBuf,
        /// Between rows: `linear` (default) or `hold`.
        #[serde(default)]
        interpolation: Interpolation,
        /// After the last row: hold its value (false, default) or start again from the first
        /// row (true; the period is the last row's `t_s`, and the last row must equal the first).
        #[serde(default)]
        repeat: bool,
        /// The rows, once read ([`crate::Config::load`] reads them); not part of the TOML.
        #[serde(skip)]
        table: Option<Arc<ReferenceTable>>,
    },
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        ReferenceConfig::Sine { amplitude_mm: 70.0, frequency_hz: 0.2, phase_rad: 0.0, offset_mm: 0.0 }
    }
}

impl From<&ReferenceConfig> for Reference {
    fn from(cfg: &ReferenceConfig) -> Self {
        match cfg {
            ReferenceConfig::Sine { amplitude_mm, frequency_hz, phase_rad, offset_mm } => {
                Reference::sine(*amplitude_mm, *frequency_hz, *phase_rad, *offset_mm)
            }
            ReferenceConfig::Steps { steps } => Reference::Steps(steps.iter().map(|s| (s[0], s[1])).collect()),
            // `Config::fin_reference` fills in an absent sweep length with the run's.
            ReferenceConfig::Chirp { amplitude_mm, f0_hz, f1_hz, offset_mm, sweep_s } => Reference::Chirp(Chirp {
                amplitude_mm: *amplitude_mm,
                f0_hz: *f0_hz,
                f1_hz: *f1_hz,
                offset_mm: *offset_mm,
                sweep_s: sweep_s.expect("a chirp's sweep_s: take the reference from Config::fin_reference"),
            }),
            // A validated config's table keeps every rule of `Table::new` (`Config::validate`
            // checks them with the file's lines); a file reference that was never read or
            // broke a rule is a config `validate` refused, so using it is a bug in the caller.
            ReferenceConfig::File { path, interpolation, repeat, table } => {
                let Some(table) = table else {
                    panic!("reference file {} was not read: load the config with Config::load", path.display())
                };
                let z = table.first_column().to_vec();
                match Table::new(table.t_s.clone(), z, *interpolation, *repeat) {
                    Ok(t) => Reference::Table(t),
                    Err(e) => panic!("reference file {}: {e}; Config::validate refuses it", path.display()),
                }
            }
        }
    }
}

/// `[controller]`: ESO gains ξ1, ξ2 (paper eq. 9) and NLEF gains k, α, δ, b0 (eqs. 20, 21).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Observer gain ξ1 in 1/s (> 0).
    pub xi1: f64,
    /// Observer gain ξ2 in 1/s² (> 0).
    pub xi2: f64,
    /// Feedback gain k (> 0).
    pub k: f64,
    /// fal exponent α (0 < α < 1).
    pub alpha: f64,
    /// fal linear-band half-width δ in mm (> 0).
    pub delta: f64,
    /// Rough input gain b0 in mm/(V·s) (> 0).
    pub b0: f64,
    /// Command saturation |u| ≤ u_max_v in volts (> 0).
    pub u_max_v: f64,
    /// `euler` or `zoh`.
    pub discretization: Discretization,
    /// How long a live change of k, b0, α, δ, u_max or the reference's amplitude or offset
    /// takes to ramp from the old value to the new one, s (0: at once; `finstack_model::live`).
    pub ramp_s: f64,
    /// A state sample older than this many periods is stale: the controller holds.
    pub stale_after_periods: u32,
    /// Measurements with |y| above this are physically impossible and rejected, mm.
    pub max_abs_y_mm: f64,
    /// iceoryx2 node names whose state samples the controller accepts besides the stack's
    /// own state sources (`fin-plant-<fin>`, `fin-hw-<fins>`): a lab's own driver, registered
    /// on purpose. Empty by default: no other node's states are used.
    pub state_nodes: Vec<String>,
    /// iceoryx2 node names whose operator commands (`fin/<id>/control`: swap, set) the
    /// controller accepts besides the `finstack` command line's and the bridge's: a lab's own
    /// operator tool, registered on purpose. Empty by default.
    pub control_nodes: Vec<String>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        let AdrcGains { xi1, xi2, k, alpha, delta, b0, u_max_v, discretization } = AdrcGains::default();
        Self {
            xi1,
            xi2,
            k,
            alpha,
            delta,
            b0,
            u_max_v,
            discretization,
            ramp_s: 0.2,
            stale_after_periods: 3,
            max_abs_y_mm: 250.0,
            state_nodes: Vec::new(),
            control_nodes: Vec::new(),
        }
    }
}

impl ControllerConfig {
    /// The gains the model's controller runs with.
    pub fn gains(&self) -> AdrcGains {
        AdrcGains {
            xi1: self.xi1,
            xi2: self.xi2,
            k: self.k,
            alpha: self.alpha,
            delta: self.delta,
            b0: self.b0,
            u_max_v: self.u_max_v,
            discretization: self.discretization,
        }
    }

    /// Sets the six tuned gains ξ1, ξ2, k, α, δ and b0 (`finstack tune`); the saturation and
    /// the discretisation stay as configured.
    pub fn set_gains(&mut self, g: &AdrcGains) {
        (self.xi1, self.xi2, self.k, self.alpha, self.delta, self.b0) = (g.xi1, g.xi2, g.k, g.alpha, g.delta, g.b0);
    }
}

/// How the plant emulator advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PlantMode {
    /// On valve sample k, advance one period and publish the state for t_{k+1}.
    #[default]
    Lockstep,
    /// Own absolute-time clock at `rate_hz`, publishing the newest state each tick.
    Freerun,
}

/// `[plant]`: the fin model (DESIGN.md §4) and the emulator process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// Point on the fin, mm from its root (paper: 105).
    pub s_mm: f64,
    /// Rod length L in mm (paper: 35).
    #[serde(rename = "L_mm")]
    pub l_mm: f64,
    /// First-order actuator lag τ in seconds; 0 is the paper's static model.
    pub actuator_lag_s: f64,
    /// Measurement dead time in seconds: the measurement published at t_k is the model's
    /// output at t_k − delay_s, held between the emulator's own steps; 0 is the paper's model.
    pub delay_s: f64,
    /// Standard deviation of Gaussian measurement noise in mm; 0 disables it.
    pub noise_std_mm: f64,
    /// Seed of the noise generator.
    pub seed: u64,
    /// f(t) in mm: disturbance and unmodelled dynamics.
    pub f_mm: FnSpec,
    /// f_θ(t) in degrees per volt.
    pub f_theta_deg: FnSpec,
    /// f_ψ(t) in degrees per volt.
    pub f_psi_deg: FnSpec,
    /// f_s1(t) in mm per volt.
    pub f_s1_mm: FnSpec,
    /// f_s2(t) in mm per volt.
    pub f_s2_mm: FnSpec,
    /// `lockstep` or `freerun`.
    pub mode: PlantMode,
    /// Tick rate of the freerun emulator in Hz.
    pub rate_hz: f64,
    /// `source_id` this emulator stamps on its samples.
    pub source_id: u32,
}

impl Default for PlantConfig {
    fn default() -> Self {
        let FinParams {
            s_mm,
            l_mm,
            actuator_lag_s,
            delay_s,
            noise_std_mm,
            seed,
            f_mm,
            f_theta_deg,
            f_psi_deg,
            f_s1_mm,
            f_s2_mm,
        } = FinParams::default();
        Self {
            s_mm,
            l_mm,
            actuator_lag_s,
            delay_s,
            noise_std_mm,
            seed,
            f_mm,
            f_theta_deg,
            f_psi_deg,
            f_s1_mm,
            f_s2_mm,
            mode: PlantMode::Lockstep,
            rate_hz: 100.0,
            source_id: 1,
        }
    }
}

impl PlantConfig {
    /// This `[plant]` with the fin model's parameters `p` (the emulator's mode, rate and
    /// source id kept): what `finstack fit` writes.
    pub fn with_params(&self, p: &FinParams) -> PlantConfig {
        PlantConfig {
            s_mm: p.s_mm,
            l_mm: p.l_mm,
            actuator_lag_s: p.actuator_lag_s,
            delay_s: p.delay_s,
            noise_std_mm: p.noise_std_mm,
            seed: p.seed,
            f_mm: p.f_mm,
            f_theta_deg: p.f_theta_deg,
            f_psi_deg: p.f_psi_deg,
            f_s1_mm: p.f_s1_mm,
            f_s2_mm: p.f_s2_mm,
            ..self.clone()
        }
    }

    /// The fin model's parameters.
    pub fn params(&self) -> FinParams {
        FinParams {
            s_mm: self.s_mm,
            l_mm: self.l_mm,
            actuator_lag_s: self.actuator_lag_s,
            delay_s: self.delay_s,
            noise_std_mm: self.noise_std_mm,
            seed: self.seed,
            f_mm: self.f_mm,
            f_theta_deg: self.f_theta_deg,
            f_psi_deg: self.f_psi_deg,
            f_s1_mm: self.f_s1_mm,
            f_s2_mm: self.f_s2_mm,
        }
    }
}

/// `[valve]`: the valve-driver process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValveConfig {
    /// Valve input range: each channel is clamped to [0, max_v] volts.
    pub max_v: f64,
    /// Without a fresh command for this many periods both channels vent (0 V).
    pub watchdog_periods: u32,
    /// `source_id` this driver stamps on its samples.
    pub source_id: u32,
}

impl Default for ValveConfig {
    fn default() -> Self {
        Self { max_v: 10.0, watchdog_periods: 3, source_id: 1 }
    }
}

/// `[fin]`: which of the stingray's fins.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FinConfig {
    /// Fin number; services are `fin/<id>/<topic>`.
    pub id: u32,
}

/// Most fins one stack drives (the stingray has twelve; a stack may span several robots'
/// worth on one machine, never more than this).
pub const MAX_FINS: u32 = 64;

/// `[fins]`: how many fins one stack drives, and the travelling wave along them. The fins
/// are `fin.id .. fin.id + count`; fin i tracks the reference with its phase less
/// `i · phase_step_rad` (step references are the same for every fin).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FinsConfig {
    /// Number of fins, 1..=[`MAX_FINS`].
    pub count: u32,
    /// Phase lag from one fin to the next, rad.
    pub phase_step_rad: f64,
}

impl Default for FinsConfig {
    fn default() -> Self {
        Self { count: 1, phase_step_rad: std::f64::consts::FRAC_PI_6 }
    }
}

/// `[ipc]`: iceoryx2 isolation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IpcConfig {
    /// iceoryx2 `global.prefix`: stacks with different prefixes never see each other.
    pub prefix: String,
}

impl Default for IpcConfig {
    fn default() -> Self {
        Self { prefix: "iox2_".into() }
    }
}

/// `[rt]`: where and how each process runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    /// Core of the controller's loop.
    pub controller_core: usize,
    /// SCHED_FIFO priority of the controller (1..=99).
    pub controller_priority: i32,
    /// Core of the plant emulator and logger (and of the valve driver unless `valve_core`).
    pub io_core: usize,
    /// Core of the valve driver (default: `io_core`). On `controller_core` it wakes without a
    /// cross-core interrupt, below the controller's priority.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub valve_core: Option<usize>,
    /// SCHED_FIFO priority of the valve driver (1..=99, below the controller's).
    pub valve_priority: i32,
    /// SCHED_FIFO priority of the plant emulator (1..=99).
    pub plant_priority: i32,
    /// Fail instead of warning when SCHED_FIFO or mlockall is refused.
    pub require_rt: bool,
    /// SCHED_FIFO priority of the hardware driver (1..=99, below the valve driver's).
    pub hardware_priority: i32,
    /// Move every interrupt and the unbound workqueues off `controller_core` for the run,
    /// and put them back afterwards (root; what the kernel refuses is recorded in the
    /// summary's `platform.settings.isolate`).
    pub isolate: bool,
}

impl Default for RtConfig {
    fn default() -> Self {
        Self {
            controller_core: 1,
            controller_priority: 80,
            io_core: 0,
            valve_core: None,
            valve_priority: 70,
            plant_priority: 60,
            require_rt: false,
            hardware_priority: 65,
            isolate: false,
        }
    }
}

impl RtConfig {
    /// The valve driver's core: `valve_core`, or `io_core`.
    pub fn valve_core(&self) -> usize {
        self.valve_core.unwrap_or(self.io_core)
    }

    /// The distinct cores the stack's processes run on, in ascending order.
    pub fn stack_cores(&self) -> Vec<usize> {
        let mut cores = vec![self.controller_core, self.io_core, self.valve_core()];
        cores.sort_unstable();
        cores.dedup();
        cores
    }
}

/// How the recording encodes its messages (`[recording] encoding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RecordingEncoding {
    /// ROS 2 CDR with `ros2msg` schemas: compact, and read by Foxglove, PlotJuggler and PyPI
    /// `mcap-ros2-support` as they are.
    #[default]
    Cdr,
    /// JSON with JSON schemas, for people who grep.
    Json,
}

/// `[recording]`: how the logger writes `recording.mcap`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingConfig {
    /// The messages' encoding.
    pub encoding: RecordingEncoding,
    /// zstd level of the MCAP chunks (1–19; 0: chunks are not compressed).
    pub zstd_level: i32,
    /// Start a new segment (`recording.<n>.mcap`, `trajectory.<n>.csv`, `logger.<n>.json`)
    /// once the current recording holds this many MB (0: no size limit).
    pub segment_mb: f64,
    /// Start a new segment after this many seconds (0: no time limit).
    pub segment_s: f64,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self { encoding: RecordingEncoding::Cdr, zstd_level: 3, segment_mb: 0.0, segment_s: 0.0 }
    }
}

impl RecordingConfig {
    /// The size a segment is rotated at, bytes (`None`: never by size).
    pub fn segment_bytes(&self) -> Option<u64> {
        (self.segment_mb > 0.0).then_some((self.segment_mb * 1e6) as u64)
    }

    /// The age a segment is rotated at (`None`: never by age).
    pub fn segment_duration(&self) -> Option<std::time::Duration> {
        (self.segment_s > 0.0).then(|| std::time::Duration::from_secs_f64(self.segment_s))
    }
}

/// `[trace]`: the kernel's record of each miss (`fin-tracer`, [`finstack run --trace`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TraceConfig {
    /// Start `fin-tracer` with the stack (root and tracefs; without them it says so and the
    /// run goes on).
    pub enabled: bool,
}

/// `[sentinel]`: one small process per core the stack uses, SCHED_FIFO above every stack
/// process, waking at `rate_hz` on an absolute-time clock and recording each wake-up later
/// than `threshold_us`: a stall of its core that the stack saw at the same moment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SentinelConfig {
    /// Start the sentinels with the stack (`finstack run`).
    pub enabled: bool,
    /// Wake-ups per second. The resolution of a stall's length is one period: a stall that
    /// begins just after a wake-up is seen up to a period short (its bound, from the previous
    /// wake-up, up to a period long). 4 kHz (250 µs) resolves the overrun of a 1 kHz loop's
    /// 1 ms deadline; at 1 kHz a sentinel could miss most of a 1.2 ms stall.
    pub rate_hz: f64,
    /// A wake-up later than this is a stall, µs.
    pub threshold_us: f64,
    /// SCHED_FIFO priority, above `rt.controller_priority`.
    pub priority: i32,
    /// Release half a sentinel period off the controller's releases (true, the default), so
    /// that one timer interrupt never wakes both and the sentinel never runs in front of the
    /// controller; false puts them together (for the A/B pair `finstack bench --compare
    /// sentinel-offset`).
    pub offset: bool,
}

impl Default for SentinelConfig {
    fn default() -> Self {
        Self { enabled: true, rate_hz: 4000.0, threshold_us: 200.0, priority: 99, offset: true }
    }
}

impl SentinelConfig {
    /// The wake-up period, ns.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }

    /// The stall threshold, ns.
    pub fn threshold_ns(&self) -> u64 {
        (self.threshold_us * 1e3).round() as u64
    }
}
