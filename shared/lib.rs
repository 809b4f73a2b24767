//! finstack: a real-time, multi-process control stack for the pneumatic soft bionic fin of
//! "Nonlinear Error Feedback Positioning Control for a Pneumatic Soft Bionic Fin via an
//! Extended State Observer" (IEEE Access, 2020, doi:10.1109/ACCESS.2020.2966037): an extended
//! state observer plus Han's `fal` feedback law ([`adrc`]) against the fin's kinematic model
//! ([`fin_model`]). `finstack sim` closes the loop in one process ([`sim`]); `finstack run`
//! runs the controller, valve driver, plant emulator and logger as separate processes.
//! Every process links this one library, so each concept lives in exactly one module.

pub mod adrc;
pub mod baseline;
pub mod bench;
pub mod claim;
pub mod cli;
pub mod config;
pub mod control;
pub mod controller;
pub mod cycle;
pub mod export;
pub mod faults;
pub mod fin_model;
pub mod ipc;
pub mod ipc_bench;
pub mod latency;
pub mod launcher;
pub mod metrics;
pub mod plant_emulator;
pub mod platform;
pub mod plot;
pub mod process;
pub mod recorder;
pub mod reference;
pub mod report;
pub mod rt;
pub mod rt_alloc;
pub mod samples;
pub mod service;
pub mod sim;
pub mod summary;
pub mod top;
pub mod trajectory;
pub mod valve;
pub mod valve_driver;

pub use adrc::{fal, Adrc, AdrcStep, Eso, Fal, Nlef};
pub use config::{
    Config, ConfigError, ControllerConfig, Discretization, FieldError, FnSpec, PlantConfig, PlantMode, ReferenceConfig,
    Wave,
};
pub use cycle::control_cycle;
pub use fin_model::{sample_time_s, FinModel, FinPlant, PlantOutput};
pub use metrics::{StepFigures, TrackingFigures};
pub use reference::{Reference, Step};
pub use sim::simulate;
pub use summary::RunSummary;
pub use trajectory::{read_trajectory, write_trajectory, TrajectoryRow, TRAJECTORY_HEADER};
pub use valve::{ValveChannels, Watchdog};
