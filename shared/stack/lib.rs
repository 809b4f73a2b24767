//! The processes of one fin's stack — controller, valve driver, plant emulator or hardware
//! driver (and its device backends), logger, the Zenoh bridge, the Foxglove live view — and
//! what they share: the command line, the readiness line, the fin's claim.

pub mod bridge;
pub mod claim;
pub mod controller;
pub mod device;
pub mod foxglove;
pub mod hardware;
pub mod logger;
pub mod origin;
pub mod plant;
pub mod process;
pub mod sentinel;
pub mod service;
pub mod tracer;
pub mod valve_driver;
