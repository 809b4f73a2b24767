//! finstack: a real-time, multi-process control stack for the pneumatic soft bionic fin of
//! "Nonlinear Error Feedback Positioning Control for a Pneumatic Soft Bionic Fin via an
//! Extended State Observer" (IEEE Access, 2020, doi:10.1109/ACCESS.2020.2966037): an extended
//! state observer plus Han's `fal` feedback law ([`Adrc`]) against the fin's kinematic model
//! ([`FinModel`]). `finstack sim` closes the loop in one process ([`simulate`]); `finstack run`
//! runs the controller, valve driver, plant emulator and logger as separate processes.
//!
//! This crate is a facade: each layer is a crate of its own under `shared/` (ARCHITECTURE.md),
//! depending only on the layers before it, so an upward import does not compile. It re-exports
//! them under their layer names:
//!
//! - [`model`] — the fin, the controller and one cycle as pure math, with its own parameters;
//! - [`config`] — the TOML configuration, its sections and rules;
//! - [`ident`] — a lab's fin identified from a run (`fit`), the gains tuned on its twin (`tune`);
//! - [`rt`] — clock, absolute-time releases, scheduling, the RT allocator, histograms;
//! - [`wire`] — the sample types and the iceoryx2 services that carry them;
//! - [`data`] — `summary.json`, the recording's reader and the run directory every reader agrees on;
//! - [`stack`] — the processes of one fin;
//! - [`view`] — figures, the HTML report, the live view, CSV export;
//! - [`ops`] — running, supervising, faulting, swapping and benchmarking a stack.

pub use finstack_config as config;
pub use finstack_data as data;
pub use finstack_ident as ident;
pub use finstack_model as model;
pub use finstack_ops as ops;
pub use finstack_rt as rt;
pub use finstack_stack as stack;
pub use finstack_view as view;
pub use finstack_wire as wire;

pub use config::{
    Config, ConfigError, ControllerConfig, Discretization, FieldError, FnSpec, PlantConfig, PlantMode, ReferenceConfig,
    Wave,
};
pub use data::summary::RunSummary;
pub use data::trajectory::{read_trajectory, write_trajectory, TRAJECTORY_HEADER};
pub use model::adrc::{fal, Adrc, AdrcStep, Eso, Fal, Nlef};
pub use model::cycle::control_cycle;
pub use model::fin_model::{sample_time_s, FinModel, FinPlant, PlantOutput};
pub use model::metrics::{StepFigures, TrackingFigures};
pub use model::params::{AdrcGains, FinParams};
pub use model::reference::{Reference, Step};
pub use model::sim::{simulate, SimSetup};
pub use model::valve_channels::{ValveChannels, Watchdog};
