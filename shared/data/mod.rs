//! The files a run directory holds and every reader agrees on: `trajectory.csv` and
//! `summary.json`.

pub mod summary;
pub mod trajectory;
