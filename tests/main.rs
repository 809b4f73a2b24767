//! The integration tests: one test binary, one module per concept (STYLE.md 13, issue 35).
//!
//! Every file under tests/ used to be its own crate, and each re-linked the library with all of
//! iceoryx2, zenoh and the Foxglove SDK. Here they are modules of one crate, sharing
//! [`common`]. A test that needs process state of its own (an environment, a signal
//! disposition, a crash) starts a process (`finstack …` or a `fin-*` service) rather than
//! relying on the test binary being its own: the binary is shared by every module.
//!
//! Tests that pin real-time work to the stack's cores, or count the RT allocator's global
//! counters in this process, hold [`common::serial`]; with one binary that lock spans every
//! module, as running the binaries one after another did before.

/// The RT allocator counts the system-allocator calls of threads marked real-time: the
/// in-process proofs of `no_alloc`, `hardware`, `hardware_omron_fins` and `reference_file`.
#[global_allocator]
static ALLOC: finstack::rt::alloc::RtAllocator = finstack::rt::alloc::RtAllocator;

mod common;

mod adrc;
mod bench;
mod bridge;
mod config;
mod data;
mod deadline;
mod errors;
mod export;
mod faults;
mod fin_model;
mod fins;
mod follow;
mod foxglove;
mod guards;
mod hardware;
mod hardware_omron_fins;
mod identify;
mod live;
mod losses;
mod no_alloc;
mod operations;
mod recording;
mod reference_file;
mod report;
mod shape;
mod sim_paper;
mod stack;
mod top;
