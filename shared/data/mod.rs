//! The files a run directory holds and every reader agrees on: `trajectory.csv`,
//! `summary.json`, and the directory `finstack sim` writes.

pub mod attribution;
pub(crate) mod sim_dir;
pub mod summary;
pub(crate) mod trajectory;
