//! What users look at: figures, the HTML report, the live terminal view and CSV export.

pub mod export;
pub mod plot;
pub mod report;
pub mod summary_text;
pub mod top;
