//! The files a run directory holds and every reader agrees on: `trajectory.csv`,
//! `summary.json`, the state of a run that outlives its processes (`run_state`), and the
//! directory `finstack sim` writes.

pub mod attribution;
pub mod recording;
pub mod run_state;
pub mod sim_dir;
pub mod summary;
pub mod trajectory;
