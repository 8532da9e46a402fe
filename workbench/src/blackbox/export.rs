//! `export`: a recording to the CSV `run --record` writes (the row of
//! [`rt_controller::blackbox::export`]), for MATLAB and pandas.

use std::io::Write;
use std::path::Path;

use rt_controller::blackbox::export::{RUN_CSV_EXTRA, write_run_row};
use rt_controller::blackbox::reader::{BlackBoxError, Item, Recording};
use rt_controller::sim::CSV_HEADER;

/// What `export` wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ExportReport {
    /// Rows written.
    pub rows: u64,
    /// Cycles without telemetry (cut off by a truncated file).
    pub partial: u64,
}

/// Write the cycles between controller times `from_s` and `to_s` to `out`.
pub fn export_csv(
    rec: &Recording,
    out: &Path,
    from_s: Option<f64>,
    to_s: Option<f64>,
) -> Result<ExportReport, BlackBoxError> {
    export_csv_with(rec, out, from_s, to_s, |_| {})
}

/// [`export_csv`], telling `progress` the fraction of the span written.
pub fn export_csv_with(
    rec: &Recording,
    out: &Path,
    from_s: Option<f64>,
    to_s: Option<f64>,
    mut progress: impl FnMut(f64),
) -> Result<ExportReport, BlackBoxError> {
    let io = |e: std::io::Error| BlackBoxError::Metadata {
        path: out.display().to_string(),
        message: e.to_string(),
    };
    let f = std::fs::File::create(out).map_err(io)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    writeln!(w, "{CSV_HEADER},{RUN_CSV_EXTRA}").map_err(io)?;
    let items = match from_s {
        Some(t) => rec.items_from(t)?,
        None => rec.items(),
    };
    let mut r = ExportReport::default();
    let mut line = String::with_capacity(512);
    for item in items {
        let Item::Cycle(c) = item? else { continue };
        let t_s = rec.t_of(c.log_time_ns);
        if from_s.is_some_and(|from| t_s < from) {
            continue;
        }
        if to_s.is_some_and(|to| t_s > to) {
            break;
        }
        progress(rec.fraction_at(t_s, from_s, to_s));
        let Some(t) = &c.telemetry else {
            r.partial += 1;
            continue;
        };
        line.clear();
        write_run_row(t, &mut line);
        line.push('\n');
        w.write_all(line.as_bytes()).map_err(io)?;
        r.rows += 1;
    }
    w.flush().map_err(io)?;
    Ok(r)
}
