//! The fin and its controller as pure math: no clock, no IPC, no process. Everything here
//! is deterministic, so `finstack sim` and the processes of `finstack run` agree bit for bit.

pub mod adrc;
pub(crate) mod cycle;
pub(crate) mod fin_model;
pub(crate) mod metrics;
pub(crate) mod reference;
pub(crate) mod sim;
pub(crate) mod valve_channels;
