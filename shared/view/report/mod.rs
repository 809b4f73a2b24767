//! `finstack report DIR` (DESIGN.md §6–7): the figures and one self-contained `report.html`
//! for any run directory.
//!
//! - `finstack sim` directories (`config.toml`, `trajectory.csv`, `summary.json`) get the
//!   paper's figures: tracking z_d, z and error r against t (Fig. 9 for a sine, Fig. 11 for
//!   steps), the ESO estimates ẑ1 against z and ẑ2 (Fig. 10 / Fig. 12) and the command u with
//!   the saturation limits ±u_max.
//! - `finstack run` directories add the latency percentile distribution of every `.hgrm`
//!   file with the deadline, and the `response` of every cycle (publish − release, from the
//!   telemetry in `recording.mcap`) with the deadline misses marked.
//! - A directory with only `.hgrm` files (and perhaps `bench.json`) gets the percentile plot.
//!
//! Figures go to `DIR/figures/<name>.svg` and `.png`; `DIR/report.html` inlines every SVG
//! and holds the tables of `summary.json`. Nothing in the page loads another file.
//!
//! Three steps, one module each: `load` reads the run directory once, `figures` draws from
//! what it read, `html` writes the page (inlining the SVGs just drawn).

use std::path::{Path, PathBuf};

use crate::plot::PlotError;

mod figures;
mod html;
mod load;

pub use figures::NO_DEADLINE_MEASURES;
pub use html::hgrm_value_at;
use load::RunData;

/// Sub-directory of the run directory that holds the figures.
pub const FIGURES_DIR: &str = "figures";
/// The report page, in the run directory.
pub const REPORT_HTML: &str = "report.html";
/// `.hgrm` measures in the order they are plotted and tabled (DESIGN.md §3); other `.hgrm`
/// files follow in name order.
pub const MEASURE_ORDER: [&str; 7] =
    ["wake", "compute", "response", "actuation", "state_age", "wake_co", "response_co"];
/// The bound the paper claims for |r| after the first second of the sine, mm.
pub const PAPER_ERROR_BOUND_MM: f64 = 5.0;

/// Why a report could not be written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReportError {
    /// The run directory does not exist or is not a directory.
    #[error("{path} is not a directory")]
    NotADirectory {
        /// The path given.
        path: PathBuf,
    },
    /// Neither `trajectory.csv`, nor `fins/<id>/trajectory.csv`, nor any `.hgrm` file is there.
    #[error("{dir}: nothing to report (no trajectory.csv, no fins/<id>/trajectory.csv and no .hgrm file)")]
    NothingToReport {
        /// The run directory.
        dir: PathBuf,
    },
    /// A file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file is malformed.
    #[error("{path}: {detail}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        detail: String,
    },
    /// A figure could not be drawn or written.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// A file could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// One figure, written twice.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FigureFile {
    /// Short name, the files' stem: `tracking`, `observer`, `command`, `latency`,
    /// `response_timeline`.
    pub name: String,
    /// The title drawn on it.
    pub title: String,
    /// The SVG file.
    pub svg: PathBuf,
    /// The PNG file.
    pub png: PathBuf,
}

/// What [`write_report`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReportFiles {
    /// `report.html`.
    pub html: PathBuf,
    /// The figures, in page order.
    pub figures: Vec<FigureFile>,
}

impl ReportFiles {
    /// Every file written: the page, then each figure's SVG and PNG.
    pub fn paths(&self) -> Vec<&Path> {
        let mut v = vec![self.html.as_path()];
        for f in &self.figures {
            v.push(&f.svg);
            v.push(&f.png);
        }
        v
    }

    /// The figure called `name`, if it was drawn.
    pub fn figure(&self, name: &str) -> Option<&FigureFile> {
        self.figures.iter().find(|f| f.name == name)
    }
}

/// Draws the figures of `run_dir` and writes its `report.html` (see the module doc).
pub fn write_report(run_dir: &Path) -> Result<ReportFiles, ReportError> {
    let run = RunData::load(run_dir)?;
    let fig_dir = run_dir.join(FIGURES_DIR);
    std::fs::create_dir_all(&fig_dir).map_err(|source| ReportError::Write { path: fig_dir.clone(), source })?;
    let figures = figures::draw_all(&run, &fig_dir)?;
    let html_path = run_dir.join(REPORT_HTML);
    let page = html::html_page(&run, &figures)?;
    std::fs::write(&html_path, page).map_err(|source| ReportError::Write { path: html_path.clone(), source })?;
    Ok(ReportFiles { html: html_path, figures })
}

fn read_text(path: &Path) -> Result<String, ReportError> {
    std::fs::read_to_string(path).map_err(|source| ReportError::Read { path: path.to_path_buf(), source })
}

fn parse_err(path: &Path, detail: impl std::fmt::Display) -> ReportError {
    ReportError::Parse { path: path.to_path_buf(), detail: detail.to_string() }
}
