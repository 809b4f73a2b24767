//! The progress of `finstack run` and `finstack bench`, on stderr so that stdout stays the
//! table a script reads. On a terminal it is an `indicatif` bar redrawn in place; anywhere
//! else (CI logs, a file) it is a plain line now and then, since a redrawn bar would fill a
//! log with carriage returns.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// How often `finstack run` writes its plain line: often enough to show it is alive, rarely
/// enough to keep a CI log short.
const RUN_LINE_EVERY: Duration = Duration::from_secs(5);

/// Progress towards an expected total time.
pub struct Progress {
    start: Instant,
    total: Duration,
    kind: Kind,
    view: View,
}

/// Whose progress it is: the plain lines of the two commands differ.
enum Kind {
    /// `finstack run` of a config whose loop runs `run_s`.
    Run { run_s: f64 },
    /// `finstack bench`, one line per phase.
    Bench,
}

enum View {
    Off,
    Bar(ProgressBar),
    Lines { last: Instant },
}

impl Progress {
    /// `finstack run`'s progress: `total` is the run's expected length, `run_s` the loop's
    /// duration as the line names it.
    pub fn for_run(enabled: bool, run_s: f64, total: Duration) -> Self {
        Self::new(enabled, total, Kind::Run { run_s }, &format!("{run_s:.1}"))
    }

    /// `finstack bench`'s progress: `total` is an estimate, hence the `~`.
    pub fn for_bench(enabled: bool, total: Duration) -> Self {
        Self::new(enabled, total, Kind::Bench, &format!("~{:.0}", total.as_secs_f64()))
    }

    fn new(enabled: bool, total: Duration, kind: Kind, total_label: &str) -> Self {
        let start = Instant::now();
        let view = if !enabled {
            View::Off
        } else if std::io::stderr().is_terminal() {
            View::Bar(bar(total, total_label))
        } else {
            View::Lines { last: start }
        };
        Self { start, total, kind, view }
    }

    /// Moves the bar to the time elapsed; `finstack run` also writes its periodic plain line.
    pub fn tick(&mut self) {
        match &mut self.view {
            View::Off => {}
            View::Bar(bar) => bar.set_position(position_ms(self.start.elapsed(), self.total)),
            View::Lines { last } => {
                if matches!(self.kind, Kind::Run { .. }) && last.elapsed() >= RUN_LINE_EVERY {
                    *last = Instant::now();
                    eprintln!("{}", self.plain_line(""));
                }
            }
        }
    }

    /// Names the phase now running (`finstack bench`); in plain mode, as a line of its own.
    pub fn phase(&mut self, what: &str) {
        match &self.view {
            View::Off => {}
            View::Bar(bar) => {
                bar.set_message(what.to_string());
                bar.set_position(position_ms(self.start.elapsed(), self.total));
            }
            View::Lines { .. } => eprintln!("{}", self.plain_line(what)),
        }
    }

    /// Leaves the bar drawn where it is and moves stderr to a new line.
    pub fn finish(&self) {
        if let View::Bar(bar) = &self.view {
            bar.finish();
        }
    }

    fn plain_line(&self, what: &str) -> String {
        let elapsed = self.start.elapsed().as_secs_f64();
        let percent = (elapsed / self.total.as_secs_f64()).min(1.0) * 100.0;
        match self.kind {
            Kind::Run { run_s } => format!("finstack: running, {percent:.0} % of {run_s:.1} s"),
            Kind::Bench => {
                let total_s = self.total.as_secs_f64();
                format!("finstack bench: {percent:.0} % ({elapsed:.0} s of ~{total_s:.0} s): {what}")
            }
        }
    }
}

/// The bar counts milliseconds, so that a short run still moves smoothly.
fn bar(total: Duration, total_label: &str) -> ProgressBar {
    let style = ProgressStyle::with_template("[{bar:40}] {percent:>3} % of {prefix} s  {msg}")
        .expect("the template is valid")
        .progress_chars("# ");
    let bar = ProgressBar::with_draw_target(Some(total_ms(total)), ProgressDrawTarget::stderr());
    bar.set_style(style);
    bar.set_prefix(total_label.to_string());
    bar
}

fn total_ms(total: Duration) -> u64 {
    u64::try_from(total.as_millis()).unwrap_or(u64::MAX).max(1)
}

fn position_ms(elapsed: Duration, total: Duration) -> u64 {
    u64::try_from(elapsed.as_millis()).unwrap_or(u64::MAX).min(total_ms(total))
}
