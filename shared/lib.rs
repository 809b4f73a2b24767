//! finstack: a real-time, multi-process control stack for the pneumatic soft bionic fin of
//! "Nonlinear Error Feedback Positioning Control for a Pneumatic Soft Bionic Fin via an
//! Extended State Observer" (IEEE Access, 2020, doi:10.1109/ACCESS.2020.2966037): an extended
//! state observer plus Han's `fal` feedback law ([`model::adrc`]) against the fin's kinematic model
//! ([`model::fin_model`]). `finstack sim` closes the loop in one process ([`model::sim`]); `finstack run`
//! runs the controller, valve driver, plant emulator and logger as separate processes.
//! Every process links this one library, so each concept lives in exactly one module.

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
pub use model::valve::{ValveChannels, Watchdog};
