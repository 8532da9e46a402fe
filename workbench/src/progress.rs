//! Progress of the offline commands (`simulate`, `reproduce`, `campaign`,
//! `replay`) on stderr, shown once a command has run for more than two
//! seconds: a bar with the elapsed time and an ETA on a terminal
//! (indicatif), one line every 10 % with the ETA otherwise (a log, a pipe,
//! CI). One definition for every command.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Shown only after this long: a short command prints nothing.
const QUIET_FOR: Duration = Duration::from_secs(2);

/// Progress of `total` units of work.
#[derive(Debug)]
pub struct Progress {
    what: String,
    unit: &'static str,
    total: u64,
    started: Instant,
    bar: Option<ProgressBar>,
    shown: bool,
    last_decile: u64,
}

impl Progress {
    /// `what` names the command in the lines; `unit` the work ("runs",
    /// "%" for a fraction).
    pub fn new(what: &str, total: u64, unit: &'static str) -> Self {
        let total = total.max(1);
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden());
            let template = if unit == "%" {
                "{prefix}: [{bar:30}] {percent:>3} %, {elapsed} elapsed, ETA {eta}"
            } else {
                "{prefix}: [{bar:30}] {pos}/{len} {msg}, {elapsed} elapsed, ETA {eta}"
            };
            if let Ok(style) = ProgressStyle::with_template(template) {
                bar.set_style(style.progress_chars("#>."));
            }
            bar.set_prefix(what.to_string());
            bar.set_message(unit);
            bar
        });
        Self {
            what: what.to_string(),
            unit,
            total,
            started: Instant::now(),
            bar,
            shown: false,
            last_decile: 0,
        }
    }

    /// A fraction of a run in [0, 1] (`simulate`), as per mille.
    pub fn fraction(what: &str) -> Self {
        Self::new(what, 1000, "%")
    }

    /// `done` of the total units are finished.
    pub fn set(&mut self, done: u64) {
        let done = done.min(self.total);
        let elapsed = self.started.elapsed();
        if !self.shown && elapsed < QUIET_FOR {
            if let Some(bar) = &self.bar {
                bar.set_position(done);
            }
            return;
        }
        if let Some(bar) = &self.bar {
            if !self.shown {
                bar.set_draw_target(ProgressDrawTarget::stderr());
                self.shown = true;
            }
            bar.set_position(done);
            if done >= self.total {
                bar.finish();
            }
            return;
        }
        self.shown = true;
        let decile = done * 10 / self.total;
        if decile > self.last_decile {
            self.last_decile = decile;
            let el = elapsed.as_secs_f64();
            let eta = el * (self.total - done) as f64 / done.max(1) as f64;
            let amount = if self.unit == "%" {
                String::new()
            } else {
                format!("{done}/{} {}, ", self.total, self.unit)
            };
            let _ = writeln!(
                std::io::stderr().lock(),
                "{}: {:3} % ({amount}{el:.1} s, ETA {eta:.0} s)",
                self.what,
                decile * 10
            );
        }
    }

    /// A fraction done (`simulate`'s callback).
    pub fn set_fraction(&mut self, f: f64) {
        let f = if f.is_finite() {
            f.clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.set((f * self.total as f64).round() as u64);
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if let Some(bar) = &self.bar
            && !bar.is_finished()
        {
            bar.abandon();
        }
    }
}

/// `simulate`'s progress callback for a run named `what`.
pub fn printer(what: &str) -> impl FnMut(f64) + use<> {
    let mut p = Progress::fraction(what);
    move |f| p.set_fraction(f)
}
