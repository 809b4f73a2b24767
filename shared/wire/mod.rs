//! What crosses a process boundary: the fixed-size sample types and the iceoryx2 services
//! that carry them.

pub mod ipc;
pub mod samples;
