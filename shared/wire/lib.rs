//! What crosses a process boundary: the fixed-size sample types and the iceoryx2 services
//! that carry them, and the Zenoh keys that carry them across machines.

pub mod encoding;
pub mod ipc;
pub mod recording;
pub mod samples;
pub mod tally;
pub mod zenoh;
