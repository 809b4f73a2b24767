//! finstack-model: the fin and its controller as pure math — no clock, no IPC, no process,
//! no config file. Everything here is deterministic, so `finstack sim` and the processes of
//! `finstack run` agree bit for bit. Its parameters are its own ([`params`]); the config
//! crate, one layer up, fills them from TOML.

pub mod adrc;
pub mod cycle;
pub mod fin_model;
pub mod live;
pub mod metrics;
pub mod params;
pub mod reference;
pub mod reference_table;
pub mod sim;
pub mod valve_channels;
