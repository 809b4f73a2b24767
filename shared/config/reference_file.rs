//! `[reference] kind = "file"`: z_d(t) as rows of a CSV file, read once when the config is
//! loaded (never in the control cycle), and the rules its rows must keep.
//!
//! The file has a header and one row per time: `t_s` and either `z_mm` (one reference for
//! every fin) or one `fin_<id>` column per fin (`fin_0`, `fin_1`, …, the global fin id in
//! decimal), in mm. Columns may come in any order; blank space around a cell is ignored; lines
//! starting with `#` are comments. Every rule names the file, its line and column.

use std::path::Path;

use crate::validator::Validator;

/// Cell-level problems reported one by one before the rest are counted in one line.
const MAX_CELL_ERRORS: usize = 10;

/// A reference file's rows as read, before the rules of [`check`].
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceTable {
    /// Each row's time, s.
    pub t_s: Vec<f64>,
    /// Each row's line in the file (1 is the first line), for messages.
    pub lines: Vec<u64>,
    /// The values, mm.
    pub columns: TableColumns,
}

/// Whose reference a file gives.
#[derive(Debug, Clone, PartialEq)]
pub enum TableColumns {
    /// A `z_mm` column: one reference for every fin.
    Common(Vec<f64>),
    /// `fin_<id>` columns, in ascending id: each fin's own reference.
    PerFin(Vec<(u32, Vec<f64>)>),
}

impl ReferenceTable {
    /// The values fin `id` tracks: the `z_mm` column, or its `fin_<id>` column.
    pub fn column_for(&self, id: u32) -> Option<&[f64]> {
        match &self.columns {
            TableColumns::Common(z) => Some(z),
            TableColumns::PerFin(cols) => cols.iter().find(|(fin, _)| *fin == id).map(|(_, z)| z.as_slice()),
        }
    }

    /// The table of fin `id` alone: its column as the common one (unchanged for `z_mm`, or when
    /// the fin has no column).
    pub fn for_fin(&self, id: u32) -> ReferenceTable {
        match (&self.columns, self.column_for(id)) {
            (TableColumns::PerFin(_), Some(z)) => ReferenceTable {
                t_s: self.t_s.clone(),
                lines: self.lines.clone(),
                columns: TableColumns::Common(z.to_vec()),
            },
            _ => self.clone(),
        }
    }

    /// The first value column: the one a table not narrowed to a fin ([`Self::for_fin`]) is
    /// evaluated with (fin `fin.id`'s when the file has a column per fin from `fin.id` on).
    pub fn first_column(&self) -> &[f64] {
        match &self.columns {
            TableColumns::Common(z) => z,
            TableColumns::PerFin(cols) => cols.first().map_or(&[], |(_, z)| z.as_slice()),
        }
    }

    /// `(name, values)` of every value column.
    fn named_columns(&self) -> Vec<(String, &[f64])> {
        match &self.columns {
            TableColumns::Common(z) => vec![("z_mm".to_string(), z.as_slice())],
            TableColumns::PerFin(cols) => cols.iter().map(|(id, z)| (format!("fin_{id}"), z.as_slice())).collect(),
        }
    }
}

/// `reference.path (<file>, line N, column C)`: where a cell's rule was broken.
fn at(path: &Path, line: u64, column: &str) -> String {
    format!("reference.path ({}, line {line}, column {column})", path.display())
}

fn quoted(path: &Path) -> String {
    format!("{:?}", path.display().to_string())
}

/// Counts cell-level errors so that a broken file gives ten lines, not ten thousand.
struct Capped<'a> {
    v: &'a mut Validator,
    count: usize,
}

impl Capped<'_> {
    fn push(&mut self, field: &str, value: &str, rule: &str) {
        self.count += 1;
        if self.count <= MAX_CELL_ERRORS {
            self.v.push(field, value, rule);
        }
    }

    fn finish(self, path: &Path, what: &str) {
        if self.count > MAX_CELL_ERRORS {
            self.v.push(
                "reference.path",
                &quoted(path),
                &format!("{} more {what} (the first {MAX_CELL_ERRORS} are above)", self.count - MAX_CELL_ERRORS),
            );
        }
    }
}

/// Which column of the file holds what.
struct Header {
    t_s: usize,
    values: Vec<(String, Option<u32>, usize)>,
}

fn parse_header(path: &Path, names: &csv::StringRecord, v: &mut Validator) -> Option<Header> {
    let file = quoted(path);
    if names.iter().all(str::is_empty) {
        v.push("reference.path", &file, "has no header: its first line must name the columns, e.g. t_s,z_mm");
        return None;
    }
    let mut t_s = None;
    let mut values: Vec<(String, Option<u32>, usize)> = Vec::new();
    let mut ok = true;
    for (i, name) in names.iter().enumerate() {
        let fin = name.strip_prefix("fin_").and_then(|n| n.parse::<u32>().ok().filter(|id| id.to_string() == n));
        let seen = (name == "t_s" && t_s.is_some()) || values.iter().any(|(n, _, _)| n == name);
        if seen {
            v.push("reference.path", &file, &format!("column {name:?} appears twice in the header"));
            ok = false;
        } else if name == "t_s" {
            t_s = Some(i);
        } else if name == "z_mm" || fin.is_some() {
            values.push((name.to_string(), fin, i));
        } else {
            v.push(
                "reference.path",
                &file,
                &format!("column {name:?} of the header is none of t_s, z_mm, fin_<id> (e.g. fin_0)"),
            );
            ok = false;
        }
    }
    let common = values.iter().any(|(_, fin, _)| fin.is_none());
    let per_fin = values.iter().any(|(_, fin, _)| fin.is_some());
    if t_s.is_none() {
        v.push("reference.path", &file, "has no t_s column (the time of each row, s)");
        ok = false;
    }
    if common && per_fin {
        v.push(
            "reference.path",
            &file,
            "has both z_mm and fin_<id> columns: z_mm is one reference for every fin, fin_<id> one per fin; use one kind",
        );
        ok = false;
    } else if !common && !per_fin {
        v.push("reference.path", &file, "has no value column: z_mm (every fin) or fin_<id> (one per fin), in mm");
        ok = false;
    }
    values.sort_by_key(|(_, fin, _)| *fin);
    match t_s {
        Some(t_s) if ok => Some(Header { t_s, values }),
        _ => None,
    }
}

/// Reads the rows of `path`, recording every problem of the file itself (it cannot be read,
/// its header, a cell that is not a finite number) in `v`; `None` if there was one.
pub(crate) fn read(path: &Path, v: &mut Validator) -> Option<ReferenceTable> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) => {
            v.push("reference.path", &quoted(path), &format!("cannot be read: {e}"));
            return None;
        }
    };
    let mut reader = csv::ReaderBuilder::new().trim(csv::Trim::All).comment(Some(b'#')).from_reader(bytes.as_slice());
    let header = match reader.headers() {
        Ok(names) => parse_header(path, &names.clone(), v)?,
        Err(e) => {
            v.push("reference.path", &quoted(path), &format!("has no readable header: {e}"));
            return None;
        }
    };
    let mut t_s = Vec::new();
    let mut lines = Vec::new();
    let mut values: Vec<Vec<f64>> = vec![Vec::new(); header.values.len()];
    let mut cells = Capped { v: &mut *v, count: 0 };
    for record in reader.records() {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                let line = e.position().map_or(0, csv::Position::line);
                let why = match e.kind() {
                    csv::ErrorKind::UnequalLengths { expected_len, len, .. } => {
                        format!("has {len} cells where the header has {expected_len}")
                    }
                    _ => e.to_string(),
                };
                cells.push(&format!("reference.path ({}, line {line})", path.display()), "a row", &why);
                continue;
            }
        };
        let line = record.position().map_or(0, csv::Position::line);
        let mut cell = |index: usize, name: &str| -> f64 {
            let text = record.get(index).unwrap_or("");
            match text.parse::<f64>() {
                Ok(x) if x.is_finite() => x,
                Ok(_) => {
                    cells.push(&at(path, line, name), text, "must be a finite number");
                    f64::NAN
                }
                Err(_) => {
                    cells.push(&at(path, line, name), &format!("{text:?}"), "must be a number");
                    f64::NAN
                }
            }
        };
        t_s.push(cell(header.t_s, "t_s"));
        for (col, (name, _, index)) in values.iter_mut().zip(&header.values) {
            col.push(cell(*index, name));
        }
        lines.push(line);
    }
    let failed = cells.count > 0;
    cells.finish(path, "cells are not finite numbers or rows have the wrong number of cells");
    if failed {
        return None;
    }
    let columns = if header.values.iter().all(|(_, fin, _)| fin.is_some()) {
        TableColumns::PerFin(header.values.iter().zip(values).map(|((_, fin, _), z)| (fin.unwrap_or(0), z)).collect())
    } else {
        TableColumns::Common(values.into_iter().next().unwrap_or_default())
    };
    Some(ReferenceTable { t_s, lines, columns })
}

/// What the rows are checked against besides themselves.
pub(crate) struct Limits<'a> {
    /// `controller.max_abs_y_mm`: a value beyond it could never be measured.
    pub max_abs_y_mm: f64,
    /// `reference.repeat`.
    pub repeat: bool,
    /// The fins the stack drives (empty when `[fins]` is itself broken).
    pub fins: &'a [u32],
}

/// The rules of a table that was read: rows, times, range, the repeat's closure and the fins'
/// columns.
pub(crate) fn check(v: &mut Validator, path: &Path, table: &ReferenceTable, limits: &Limits<'_>) {
    let file = quoted(path);
    if table.t_s.is_empty() {
        v.push("reference.path", &file, "has no data rows (a header and at least one row are needed)");
        return;
    }
    let line = |i: usize| table.lines.get(i).copied().unwrap_or(0);
    let mut cells = Capped { v: &mut *v, count: 0 };
    if table.t_s[0] != 0.0 {
        cells.push(&at(path, line(0), "t_s"), &table.t_s[0].to_string(), "the first row must be at t_s = 0");
    }
    for i in 1..table.t_s.len() {
        if table.t_s[i] <= table.t_s[i - 1] {
            cells.push(
                &at(path, line(i), "t_s"),
                &table.t_s[i].to_string(),
                &format!("times must be strictly increasing (previous is {})", table.t_s[i - 1]),
            );
        }
    }
    let columns = table.named_columns();
    let max = limits.max_abs_y_mm;
    if max.is_finite() && max > 0.0 {
        for (name, z) in &columns {
            for (i, value) in z.iter().enumerate().filter(|(_, value)| value.abs() > max) {
                cells.push(
                    &at(path, line(i), name),
                    &value.to_string(),
                    &format!("must satisfy |z| <= controller.max_abs_y_mm = {max}"),
                );
            }
        }
    }
    cells.finish(path, "cells break a rule");
    if limits.repeat {
        let last = table.t_s.len() - 1;
        if last == 0 {
            v.push("reference.repeat", "true", "needs two rows at least: the period is the last row's t_s");
        }
        for (name, z) in columns.iter().filter(|(_, z)| last > 0 && z[last] != z[0]) {
            v.push(
                "reference.repeat",
                "true",
                &format!(
                    "the last row (line {}, t_s = {}) must equal the first, closing the period: column {name} is {} at t_s = 0 and {} at t_s = {}",
                    line(last),
                    table.t_s[last],
                    z[0],
                    z[last],
                    table.t_s[last]
                ),
            );
        }
    }
    if let TableColumns::PerFin(cols) = &table.columns {
        let (Some(first), Some(last)) = (limits.fins.first(), limits.fins.last()) else { return };
        for id in limits.fins.iter().filter(|id| cols.iter().all(|(fin, _)| fin != *id)) {
            v.push(
                "reference.path",
                &file,
                &format!(
                    "has no column fin_{id} for fin {id} (the fins are fin.id .. fin.id + fins.count = {first}..{})",
                    last + 1
                ),
            );
        }
    }
}
