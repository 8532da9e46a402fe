//! `export`: a recording to the CSV `run --record` writes (same columns,
//! same number formatting), for MATLAB and pandas.

use std::io::Write;
use std::path::Path;

use shield_control::Fault;
use shield_plant::PlantState;
use shield_program::codes::safe_reason;
use shield_protocol::ControllerTelemetry;

use super::reader::{BlackBoxError, Item, Recording};
use crate::sim::{CSV_HEADER, Row, placeholder_output};

/// Columns `run --record` adds to the simulation's.
pub const RUN_CSV_EXTRA: &str = "seq,wake_latency_ns,compute_ns,overruns,valid_lag_ns";

/// The primary fault a telemetry sample reports.
fn fault_of(t: &ControllerTelemetry) -> Option<Fault> {
    if t.safe == 0 {
        return None;
    }
    Fault::ALL
        .into_iter()
        .find(|f| safe_reason(Some(*f)).as_u32() == t.safe_reason)
}

/// The CSV row of one recorded cycle.
pub fn row_of(t: &ControllerTelemetry) -> Row {
    let mut out = placeholder_output(t.f_u_n, fault_of(t));
    out.f_u_law_n = t.f_u_law_n;
    out.x1d = t.x1d_m;
    out.x2d = t.x2d_mps;
    out.z_used = t.z_hat_m;
    out.signals.u = t.u_n;
    out.signals.eta1 = t.eta1;
    out.signals.eta2 = t.eta2;
    out.signals.eta3 = t.eta3;
    out.state.theta1 = t.theta1;
    out.state.theta2 = t.theta2;
    out.state.theta3 = t.theta3;
    out.state.d_hat = t.d_hat;
    out.state.sigma0_hat = t.sigma0_hat;
    out.state.sigma1_hat = t.sigma1_hat;
    out.state.j2_hat = t.j2_hat;
    out.load.f_hat_n = t.f_hat_n;
    out.load.v_limit_mps = t.v_limit_mps;
    out.load.thrust_limited = t.thrust_limited != 0;
    Row {
        t: t.t_s,
        plant: PlantState {
            x1: t.x1_m,
            x2: t.x2_mps,
            z: t.truth_z_m,
        },
        f_applied: t.f_u_applied_n,
        out,
    }
}

/// Append the row `run --record` writes for this cycle (no newline).
pub fn write_run_row(t: &ControllerTelemetry, line: &mut String) {
    use std::fmt::Write as _;
    row_of(t).write_csv(line);
    // How old the sample was at this cycle's deadline (negative: a lockstep
    // answer valid after it).
    let valid_lag_ns = i128::from(t.t_valid_ns) - i128::from(t.measurement_t_valid_ns);
    let _ = write!(
        line,
        ",{},{},{},{},{}",
        t.measurement_seq, t.wake_latency_ns, t.compute_ns, t.overruns, valid_lag_ns
    );
}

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
