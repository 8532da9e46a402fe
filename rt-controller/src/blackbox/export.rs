//! The CSV row of a recorded cycle: what `run --record` writes and the
//! workbench's `export` writes from a recording (same columns, same number
//! formatting), for MATLAB and pandas.

use shield_control::Fault;
use shield_plant::PlantState;
use shield_program::codes::safe_reason;
use shield_protocol::ControllerTelemetry;

use crate::sim::{Row, placeholder_output};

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
