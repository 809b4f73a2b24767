//! Operating a stack: start and supervise it (`run`), inject faults, swap its state source,
//! and measure it against the platform (`bench`).

pub(crate) mod baseline;
pub mod bench;
pub mod child;
pub mod faults;
pub mod ipc_bench;
pub(crate) mod launcher;
pub(crate) mod merge;
pub(crate) mod progress;
pub mod remote;
pub(crate) mod run_dir;
pub(crate) mod swap;
