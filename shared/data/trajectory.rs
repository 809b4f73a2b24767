//! `trajectory.csv` (DESIGN.md §6): one row per cycle, written identically by `finstack sim`
//! and by the logger of `finstack run`, floats printed round-trip exact (Rust `{}` of f64).

use std::io::{self, BufRead, Write};

use finstack_model::cycle::TrajectoryRow;

/// The header line of `trajectory.csv`.
pub const TRAJECTORY_HEADER: &str = "k,t_s,z_d_mm,z_mm,z1_hat_mm,z2_hat,u_v,r_mm";

/// Writes one row as one CSV line.
pub fn write_row<W: Write>(w: &mut W, row: &TrajectoryRow) -> io::Result<()> {
    writeln!(
        w,
        "{},{},{},{},{},{},{},{}",
        row.k, row.t_s, row.z_d_mm, row.y_mm, row.z1_hat_mm, row.z2_hat, row.u_v, row.r_mm
    )
}

/// Parses one CSV line written by [`write_row`].
pub fn parse_row(line: &str) -> Option<TrajectoryRow> {
    let mut it = line.trim_end().split(',');
    let k = it.next()?.parse().ok()?;
    let mut f = || it.next()?.parse::<f64>().ok();
    let row =
        TrajectoryRow { k, t_s: f()?, z_d_mm: f()?, y_mm: f()?, z1_hat_mm: f()?, z2_hat: f()?, u_v: f()?, r_mm: f()? };
    Some(row)
}

/// Writes a whole trajectory (header and rows).
pub fn write_trajectory<W: Write>(w: &mut W, rows: &[TrajectoryRow]) -> io::Result<()> {
    writeln!(w, "{TRAJECTORY_HEADER}")?;
    for row in rows {
        write_row(w, row)?;
    }
    Ok(())
}

/// Reads a `trajectory.csv`; fails on a wrong header or a malformed row.
pub fn read_trajectory<R: BufRead>(r: R) -> io::Result<Vec<TrajectoryRow>> {
    let mut lines = r.lines();
    let header = lines.next().transpose()?.unwrap_or_default();
    if header.trim_end() != TRAJECTORY_HEADER {
        return Err(io::Error::new(io::ErrorKind::InvalidData, format!("unexpected header {header:?}")));
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let line = line?;
        let row = parse_row(&line)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidData, format!("malformed row {}: {line:?}", i + 1)))?;
        rows.push(row);
    }
    Ok(rows)
}
