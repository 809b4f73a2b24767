//! Operating a stack: start and supervise it (`run`), inject faults, swap its state source,
//! measure it against the platform (`bench`), and identify its fin and tune its gains (`fit`,
//! `tune`).

pub mod baseline;
pub mod bench;
pub mod child;
pub mod faults;
pub mod fit;
pub mod foxglove_remote;
pub mod ipc_bench;
pub mod launcher;
pub mod merge;
pub mod progress;
pub mod remote;
pub mod replay;
pub mod run_dir;
pub mod run_error;
pub mod set;
pub mod swap;
pub mod tune;
