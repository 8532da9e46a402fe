//! The non-real-time consumer of cycle records: recording (CSV), metrics,
//! latency statistics, telemetry publishing and the log lines the cycle
//! itself must not write.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use shield_control::metrics::{Metrics, MetricsAccumulator, Sample};
use shield_control::{Fault, LawKind};
use shield_plant::PlantState;
use shield_program::codes::{fault_bits, law_code, safe_reason};
use shield_program::{CycleRecord, Rejection};
use shield_protocol::{
    ControllerTelemetry, IpcError, QOS_LATEST, SCHEMA_VERSION, SERVICE_TELEMETRY, open_pubsub,
};
use shield_rt::LatencyHistogram;

use super::cycle::Shared;
use crate::sim::{CSV_HEADER, Row, placeholder_output};

/// What the recorder hands back at the end of the run.
#[derive(Debug, Clone)]
pub struct RecorderReport {
    /// SPEC metrics over the cycles the law ran.
    pub metrics: Metrics,
    /// Wake-up latency of every cycle.
    pub wake: LatencyHistogram,
    /// Compute time of every cycle.
    pub compute: LatencyHistogram,
    /// Records consumed (= cycles recorded).
    pub records: u64,
    /// Rows written to the recording.
    pub rows_written: u64,
    /// The last record.
    pub last: Option<CycleRecord>,
    /// Telemetry samples published.
    pub telemetry_sent: u64,
}

/// Recorder settings.
#[derive(Debug, Clone)]
pub struct RecorderSettings {
    /// CSV file to write (None = no recording).
    pub record: Option<PathBuf>,
    /// iceoryx2 config of the stack.
    pub ipc: iceoryx2::config::Config,
    /// Law in use.
    pub law: LawKind,
    /// Barrier kb2 [m/s] and P_max [N], for telemetry.
    pub kb2: f64,
    /// P_max [N].
    pub p_max_n: f64,
    /// Start of the "after" window of the metrics [s].
    pub metrics_after_s: f64,
    /// RT flags obtained (set by the cycle thread at start).
    pub rt_flags: Arc<AtomicU32>,
}

/// Why the recorder stopped early.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// The telemetry service or its publisher could not be set up.
    #[error("telemetry: {0}")]
    Ipc(#[from] IpcError),
    /// The recording file could not be created or written.
    #[error("{}: {source}", path.display())]
    Record {
        /// The CSV file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Consume records until the cycle has finished and the queue is empty.
pub fn run_recorder(
    shared: Arc<Shared>,
    s: RecorderSettings,
) -> Result<RecorderReport, RecorderError> {
    let node = shield_protocol::create_node(&s.ipc, "rt-controller-telemetry")?;
    let telemetry = open_pubsub::<ControllerTelemetry>(&node, SERVICE_TELEMETRY, &QOS_LATEST)?;
    let publisher = telemetry
        .publisher_builder()
        .create()
        .map_err(|e| IpcError::Port(SERVICE_TELEMETRY, format!("{e:?}")))?;
    let record_error = |path: &PathBuf| {
        let path = path.clone();
        move |source| RecorderError::Record { path, source }
    };
    let mut csv = match &s.record {
        Some(path) => {
            let f = File::create(path).map_err(record_error(path))?;
            let mut w = BufWriter::with_capacity(1 << 20, f);
            writeln!(
                w,
                "{CSV_HEADER},seq,wake_latency_ns,compute_ns,overruns,valid_lag_ns"
            )
            .map_err(record_error(path))?;
            Some((w, path.clone()))
        }
        None => None,
    };
    let mut acc = MetricsAccumulator::new(s.metrics_after_s);
    let mut wake = LatencyHistogram::new();
    let mut compute = LatencyHistogram::new();
    let mut report_last: Option<CycleRecord> = None;
    let (mut records, mut rows, mut sent) = (0u64, 0u64, 0u64);
    let mut line = String::with_capacity(512);
    let mut last_fault: Option<Fault> = None;
    let mut schema_logged = false;
    let mut entries = 0u64;
    loop {
        let Some(r) = shared.records.pop() else {
            if shared.finished.load(Ordering::Acquire) && shared.records.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
            continue;
        };
        records += 1;
        wake.record(r.timing.wake_latency_ns);
        compute.record(r.timing.compute_ns);
        let out = r
            .out
            .unwrap_or_else(|| placeholder_output(r.f_u_sent_n, r.link_fault));
        let fault = out.fault;
        if fault != last_fault {
            match fault {
                Some(f) => {
                    if r.out.is_some() {
                        entries += u64::from(last_fault.is_none());
                    }
                    tracing::warn!(
                        t_s = r.t,
                        reason = f.describe(),
                        f_u_n = out.f_u_n,
                        "safe state"
                    );
                }
                None => tracing::info!(t_s = r.t, f_u_n = out.f_u_n, "law active"),
            }
            last_fault = fault;
        }
        if let Some(Rejection::Schema(v)) = r.rejection
            && !schema_logged
        {
            tracing::error!(
                "{}",
                shield_protocol::SchemaMismatch {
                    peer: v,
                    ours: SCHEMA_VERSION
                }
            );
            schema_logged = true;
        }
        if let Some(o) = &r.out {
            acc.push(&Sample {
                t: r.t,
                dt: r.dt,
                e1: r.measurement.x1_m - o.x1d,
                e2: r.measurement.x2_mps - o.x2d,
                f_u_law: o.f_u_law_n,
                f_u: o.f_u_n,
                barrier_ratio: o.barrier_ratio,
                p_max: s.p_max_n,
                thrust_limited: o.load.thrust_limited,
                // The true load is unknown on a machine.
                load_estimate_error_n: f64::NAN,
            });
        }
        if let Some((w, path)) = csv.as_mut() {
            line.clear();
            let m = &r.measurement;
            Row {
                t: r.t,
                plant: PlantState {
                    x1: m.x1_m,
                    x2: m.x2_mps,
                    z: m.truth_z_m,
                },
                f_applied: m.f_u_applied_n,
                out,
            }
            .write_csv(&mut line);
            use std::fmt::Write as _;
            // How old the sample was at this cycle's deadline (negative: a
            // lockstep answer valid after it), so a reader can tell a plant
            // that fell behind from a controller that did.
            let valid_lag_ns = i128::from(r.deadline_ns) - i128::from(m.t_valid_ns);
            let _ = writeln!(
                line,
                ",{},{},{},{},{}",
                m.seq,
                r.timing.wake_latency_ns,
                r.timing.compute_ns,
                r.timing.overruns,
                valid_lag_ns
            );
            w.write_all(line.as_bytes()).map_err(record_error(path))?;
            rows += 1;
        }
        let st = &out.state;
        let g = &out.signals;
        let tel = ControllerTelemetry {
            seq: r.index + 1,
            t_valid_ns: r.deadline_ns,
            cycles: r.timing.executed,
            overruns: r.timing.overruns,
            skipped_cycles: r.timing.skipped,
            wake_latency_ns: r.timing.wake_latency_ns,
            compute_ns: r.timing.compute_ns,
            wake_latency_p99_ns: wake.percentile(99.0),
            wake_latency_max_ns: wake.max(),
            measurement_age_ns: r.age_ns,
            rejected_measurements: r.rejected,
            safe_state_entries: entries,
            t_s: r.t,
            x1_m: r.measurement.x1_m,
            x2_mps: r.measurement.x2_mps,
            z_hat_m: out.z_used,
            x1d_m: out.x1d,
            x2d_mps: out.x2d,
            f_u_n: out.f_u_n,
            f_u_law_n: out.f_u_law_n,
            u_n: g.u,
            eta1: g.eta1,
            eta2: g.eta2,
            eta3: g.eta3,
            theta1: st.theta1,
            theta2: st.theta2,
            theta3: st.theta3,
            d_hat: st.d_hat,
            sigma0_hat: st.sigma0_hat,
            sigma1_hat: st.sigma1_hat,
            j2_hat: st.j2_hat,
            kb2: s.kb2,
            p_max_n: s.p_max_n,
            v_set_mps: r.v_set_mps,
            schema_version: SCHEMA_VERSION,
            safe: u32::from(fault.is_some()),
            safe_reason: safe_reason(fault).as_u32(),
            law_kind: law_code(s.law).as_u32(),
            mode: r.mode.as_u32(),
            rt_flags: s.rt_flags.load(Ordering::Relaxed),
            f_hat_n: out.load.f_hat_n,
            v_limit_mps: out.load.v_limit_mps,
            active_faults: fault_bits(out.faults),
            thrust_limited: u32::from(out.load.thrust_limited),
        };
        if publisher.send_copy(tel).is_ok() {
            sent += 1;
        }
        report_last = Some(r);
    }
    if let Some((mut w, path)) = csv {
        w.flush().map_err(record_error(&path))?;
    }
    Ok(RecorderReport {
        metrics: acc.finish(entries),
        wake,
        compute,
        records,
        rows_written: rows,
        last: report_last,
        telemetry_sent: sent,
    })
}
