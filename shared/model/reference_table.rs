//! A reference given as a table of `(t_s, z_mm)` rows (a lab's gait file), evaluated at
//! sample times without allocating: the real-time controller calls it every cycle.
//!
//! ```
//! use finstack_model::reference_table::{Interpolation, Table};
//! let t = Table::new(vec![0.0, 1.0, 2.0], vec![0.0, 10.0, 0.0], Interpolation::Linear, true).unwrap();
//! assert_eq!(t.at(0.5), 5.0);
//! assert_eq!(t.at(1.0), 10.0);
//! assert_eq!(t.at(2.5), 5.0); // repeats with period 2 s, the last row's time
//! ```

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::params::STEP_TIME_EPS_S;

/// How a table fills the time between two rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    /// A straight line from one row to the next.
    #[default]
    Linear,
    /// Each row's value until the next row (a step at every row).
    Hold,
}

/// z_d(t) from rows `(t_s, z_mm)`: the first at t = 0, strictly increasing in time.
///
/// - A sample within `STEP_TIME_EPS_S` (1e-9 s) of a row's time, or later, is at or past that
///   row (the steps' rule): there `hold` and `linear` both give exactly the row's value.
/// - Between rows i and i+1, `linear` gives `z_i + (t − t_i)/(t_{i+1} − t_i)·(z_{i+1} − z_i)`
///   and `hold` gives `z_i`.
/// - After the last row: without `repeat`, the last value holds. With `repeat`, the table is
///   periodic with period T = the last row's t_s, and the last row must equal the first (it
///   closes the loop): z_d(t) = z_d(t mod T).
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    t_s: Vec<f64>,
    z_mm: Vec<f64>,
    interpolation: Interpolation,
    repeat: bool,
}

/// Why rows do not make a [`Table`] (the config names the file's line and column instead).
#[derive(Debug, Clone, PartialEq)]
pub enum TableError {
    /// No rows.
    Empty,
    /// The two columns differ in length.
    Lengths {
        /// Number of times.
        times: usize,
        /// Number of values.
        values: usize,
    },
    /// A time or value is NaN or infinite.
    NotFinite {
        /// Row index, from 0.
        row: usize,
    },
    /// The first row is not at t = 0.
    FirstNotZero(f64),
    /// Row `row`'s time is not after the previous row's.
    NotIncreasing {
        /// Row index, from 0.
        row: usize,
    },
    /// `repeat` needs two rows at least (its period is the last row's time).
    RepeatNeedsTwoRows,
    /// `repeat`: the last row's value differs from the first's.
    RepeatNotClosed {
        /// The first row's value.
        first: f64,
        /// The last row's value.
        last: f64,
    },
}

impl fmt::Display for TableError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TableError::Empty => write!(f, "the table has no rows"),
            TableError::Lengths { times, values } => write!(f, "{times} times but {values} values"),
            TableError::NotFinite { row } => write!(f, "row {row} holds a value that is not a finite number"),
            TableError::FirstNotZero(t) => write!(f, "the first row is at t = {t}, not at t = 0"),
            TableError::NotIncreasing { row } => write!(f, "row {row}'s time is not after the previous row's"),
            TableError::RepeatNeedsTwoRows => write!(f, "a repeating table needs two rows at least"),
            TableError::RepeatNotClosed { first, last } => {
                write!(f, "a repeating table's last row must equal its first ({last} ≠ {first})")
            }
        }
    }
}

impl std::error::Error for TableError {}

impl Table {
    /// The table of rows `(t_s[i], z_mm[i])`, checked against the rules of [`Table`].
    pub fn new(t_s: Vec<f64>, z_mm: Vec<f64>, interpolation: Interpolation, repeat: bool) -> Result<Self, TableError> {
        if t_s.len() != z_mm.len() {
            return Err(TableError::Lengths { times: t_s.len(), values: z_mm.len() });
        }
        if t_s.is_empty() {
            return Err(TableError::Empty);
        }
        if let Some(row) = (0..t_s.len()).find(|&i| !(t_s[i].is_finite() && z_mm[i].is_finite())) {
            return Err(TableError::NotFinite { row });
        }
        if t_s[0] != 0.0 {
            return Err(TableError::FirstNotZero(t_s[0]));
        }
        if let Some(row) = (1..t_s.len()).find(|&i| t_s[i] <= t_s[i - 1]) {
            return Err(TableError::NotIncreasing { row });
        }
        if repeat {
            let (first, last) = (z_mm[0], z_mm[z_mm.len() - 1]);
            if t_s.len() < 2 {
                return Err(TableError::RepeatNeedsTwoRows);
            }
            if first != last {
                return Err(TableError::RepeatNotClosed { first, last });
            }
        }
        Ok(Self { t_s, z_mm, interpolation, repeat })
    }

    /// The rows' times, s.
    pub fn times(&self) -> &[f64] {
        &self.t_s
    }

    /// The rows' values, mm.
    pub fn values(&self) -> &[f64] {
        &self.z_mm
    }

    /// The period of a repeating table (the last row's time), `None` for one that holds.
    pub fn period_s(&self) -> Option<f64> {
        self.repeat.then(|| self.t_s[self.t_s.len() - 1])
    }

    /// z_d at time `t_s` (≥ 0): a binary search over the rows, no allocation.
    pub fn at(&self, t_s: f64) -> f64 {
        let t = match self.period_s() {
            Some(period) => t_s.rem_euclid(period),
            None => t_s,
        };
        // The last row at or before t (a row within the tolerance counts as reached). The
        // first row is at 0 and t ≥ 0, so there is one.
        let i = self.t_s.partition_point(|&ti| ti <= t + STEP_TIME_EPS_S).saturating_sub(1);
        let (ti, zi) = (self.t_s[i], self.z_mm[i]);
        let past = t - ti;
        match (self.interpolation, self.t_s.get(i + 1)) {
            (Interpolation::Hold, _) | (Interpolation::Linear, None) => zi,
            (Interpolation::Linear, Some(_)) if past <= STEP_TIME_EPS_S => zi,
            (Interpolation::Linear, Some(&tn)) => zi + (past / (tn - ti)).min(1.0) * (self.z_mm[i + 1] - zi),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fin_model::sample_time_s;

    fn table(rows: &[(f64, f64)], interpolation: Interpolation, repeat: bool) -> Table {
        let (t, z) = rows.iter().copied().unzip();
        Table::new(t, z, interpolation, repeat).unwrap()
    }

    const ROWS: [(f64, f64); 4] = [(0.0, 10.0), (0.3, 40.0), (0.5, -20.0), (1.0, 10.0)];

    #[test]
    fn linear_meets_every_row_exactly_at_its_sample_and_interpolates_between() {
        let t = table(&ROWS, Interpolation::Linear, false);
        let h = 0.01;
        // 0.3 and 0.5 are not exact in binary, nor are k·h: the row's value still comes out
        // exactly at the sample that lands on it
        for &(ts, z) in &ROWS {
            let k = (ts / h).round() as u64;
            assert_eq!(t.at(sample_time_s(k, h)), z, "row at {ts}");
        }
        for k in 0..=100u64 {
            let time = sample_time_s(k, h);
            let i = ROWS.iter().rposition(|r| r.0 <= time + 1e-9).unwrap();
            let want = match ROWS.get(i + 1) {
                Some(next) => ROWS[i].1 + (time - ROWS[i].0) / (next.0 - ROWS[i].0) * (next.1 - ROWS[i].1),
                None => ROWS[i].1,
            };
            assert!((t.at(time) - want).abs() < 1e-9, "k = {k}: {} vs {want}", t.at(time));
        }
        // a quarter of the way from (0.5, −20) to (1.0, 10)
        assert!((t.at(0.625) - (-20.0 + 0.25 * 30.0)).abs() < 1e-12);
    }

    #[test]
    fn hold_switches_at_the_first_sample_at_or_past_a_row_like_a_step() {
        let t = table(&ROWS, Interpolation::Hold, false);
        let h = 0.01;
        for w in ROWS.windows(2) {
            let k = (w[1].0 / h).round() as u64;
            assert_eq!(t.at(sample_time_s(k - 1, h)), w[0].1, "just before {}", w[1].0);
            assert_eq!(t.at(sample_time_s(k, h)), w[1].1, "at {}", w[1].0);
        }
        // the tolerance: 1e-9 s early counts as reached, 1e-8 s early does not
        assert_eq!(t.at(0.3 - 0.5e-9), 40.0);
        assert_eq!(t.at(0.3 - 1e-8), 10.0);
    }

    #[test]
    fn without_repeat_the_last_value_holds() {
        for interpolation in [Interpolation::Linear, Interpolation::Hold] {
            let t = table(&ROWS, interpolation, false);
            let last = ROWS[ROWS.len() - 1].1;
            for time in [1.0, 1.005, 7.0, 86_400.0] {
                assert_eq!(t.at(time), last, "{interpolation:?} at {time}");
            }
            assert_eq!(t.period_s(), None);
        }
    }

    #[test]
    fn repeat_wraps_with_the_last_rows_time_as_period() {
        let period = ROWS[ROWS.len() - 1].0;
        for interpolation in [Interpolation::Linear, Interpolation::Hold] {
            let once = table(&ROWS, interpolation, false);
            let t = table(&ROWS, interpolation, true);
            assert_eq!(t.period_s(), Some(period));
            let h = 0.01;
            let per_period = (period / h).round() as u64;
            for k in 0..=5 * per_period {
                let wrapped = sample_time_s(k % per_period, h);
                let (got, want) = (t.at(sample_time_s(k, h)), once.at(wrapped));
                assert!((got - want).abs() < 1e-9, "{interpolation:?} k = {k}: {got} vs {want}");
            }
            // every period boundary is the first row (= the last) exactly
            for n in 1..=5u64 {
                assert_eq!(t.at(sample_time_s(n * per_period, h)), ROWS[0].1, "{interpolation:?} at {n}·T");
            }
        }
        // hold's switches repeat at the same sample in every period
        let t = table(&ROWS, Interpolation::Hold, true);
        for n in 0..3u64 {
            assert_eq!(t.at(sample_time_s(100 * n + 29, 0.01)), ROWS[0].1);
            assert_eq!(t.at(sample_time_s(100 * n + 30, 0.01)), ROWS[1].1);
        }
    }

    #[test]
    fn one_row_is_a_constant() {
        let t = table(&[(0.0, 12.5)], Interpolation::Linear, false);
        assert_eq!(t.at(0.0), 12.5);
        assert_eq!(t.at(3.0), 12.5);
    }

    #[test]
    fn rows_that_break_a_rule_are_refused() {
        let new = |t: &[f64], z: &[f64], repeat| Table::new(t.to_vec(), z.to_vec(), Interpolation::Linear, repeat);
        assert_eq!(new(&[], &[], false), Err(TableError::Empty));
        assert_eq!(new(&[0.0, 1.0], &[1.0], false), Err(TableError::Lengths { times: 2, values: 1 }));
        assert_eq!(new(&[0.0, 1.0], &[1.0, f64::NAN], false), Err(TableError::NotFinite { row: 1 }));
        assert_eq!(new(&[0.5, 1.0], &[1.0, 1.0], false), Err(TableError::FirstNotZero(0.5)));
        assert_eq!(new(&[0.0, 1.0, 1.0], &[1.0, 2.0, 3.0], false), Err(TableError::NotIncreasing { row: 2 }));
        assert_eq!(new(&[0.0], &[1.0], true), Err(TableError::RepeatNeedsTwoRows));
        assert_eq!(new(&[0.0, 1.0], &[1.0, 2.0], true), Err(TableError::RepeatNotClosed { first: 1.0, last: 2.0 }));
    }
}
