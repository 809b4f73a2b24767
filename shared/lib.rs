//! finstack: a real-time, multi-process control stack for the pneumatic soft bionic fin of
//! "Nonlinear Error Feedback Positioning Control for a Pneumatic Soft Bionic Fin via an
//! Extended State Observer" (IEEE Access, 2020, doi:10.1109/ACCESS.2020.2966037): an extended
//! state observer plus Han's `fal` feedback law ([`Adrc`]) against the fin's kinematic model
//! ([`FinModel`]). `finstack sim` closes the loop in one process ([`simulate`]); `finstack run`
//! runs the controller, valve driver, plant emulator and logger as separate processes.
//!
//! Every process links this one library, and each concept lives in one module. The folders
//! are the layers, each using only those before it (`tests/layers.rs` checks it):
//!
//! - [`model`] — the fin, the controller and one cycle as pure math;
//! - [`rt`] — clock, absolute-time releases, scheduling, the RT allocator, histograms;
//! - [`wire`] — the sample types and the iceoryx2 services that carry them;
//! - [`data`] — `summary.json` and the run directory every reader agrees on;
//! - [`stack`] — the processes of one fin;
//! - [`view`] — figures, the HTML report, the live view, CSV export;
//! - [`ops`] — running, supervising, faulting, swapping and benchmarking a stack.
//!
//! What is public is what the processes, the tests and a lab's own tools use: the model's
//! types at the top level, and per layer the modules a caller needs; the rest is
//! `pub(crate)`.

pub mod cli;
pub mod config;
pub mod data;
pub mod model;
pub mod ops;
pub mod rt;
pub mod stack;
pub mod view;
pub mod wire;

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
pub use model::reference::{Reference, Step};
pub use model::sim::simulate;
pub use model::valve_channels::{ValveChannels, Watchdog};
