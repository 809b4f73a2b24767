//! The fin and its controller as pure math: no clock, no IPC, no process. Everything here
//! is deterministic, so `finstack sim` and the processes of `finstack run` agree bit for bit.

pub mod adrc;
pub mod cycle;
pub mod fin_model;
pub mod metrics;
pub mod reference;
pub mod sim;
pub mod valve_channels;
