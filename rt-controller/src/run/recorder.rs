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

use shield_program::{CycleRecord, Rejection};
use shield_protocol::{
    ControllerTelemetry, IpcError, QOS_LATEST, SCHEMA_VERSION, SERVICE_TELEMETRY, open_pubsub,
};
use shield_rt::LatencyHistogram;

use super::cycle::Shared;
use crate::blackbox::export::{RUN_CSV_EXTRA, write_run_row};
use crate::blackbox::frame::{OperatorExchange, Snapshot};
use crate::blackbox::writer::{BlackBoxWriter, EndInfo, RunInfo};
use crate::sim::{CSV_HEADER, placeholder_output};
use crate::telemetry::{TelemetryContext, telemetry_of};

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
    /// The black box, when it recorded.
    pub blackbox: Option<BlackBoxReport>,
}

/// What the black box wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct BlackBoxReport {
    /// Cycles written.
    pub cycles: u64,
    /// Files started.
    pub files: u64,
    /// Bytes written.
    pub bytes: u64,
    /// Files deleted by the disk budget or the retention.
    pub files_deleted: u64,
    /// The last file.
    pub last_file: Option<PathBuf>,
    /// How it ended (drops make it incomplete).
    pub end: EndInfo,
    /// The error that stopped it, if any (the service kept running).
    pub error: Option<String>,
}

/// The black box's settings.
#[derive(Debug, Clone)]
pub struct BlackBoxSettings {
    /// The file layer's settings.
    pub files: shield_recording::WriterConfig,
    /// The run's metadata; `t0_ns` and `wall_offset_ns` are filled when
    /// the cycle's first snapshot arrives.
    pub info: RunInfo,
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
    /// The black box (None = off).
    pub blackbox: Option<BlackBoxSettings>,
}

/// The black box inside the recorder thread: created at the first
/// snapshot (which carries the schedule's start), fed frame by frame, and
/// switched off (logged, counted) on a file error so the service goes on.
struct BlackBox {
    settings: Option<BlackBoxSettings>,
    writer: Option<BlackBoxWriter>,
    pending_exchange: Option<OperatorExchange>,
    pending_snapshot: Option<Box<Snapshot>>,
    exchanges: Vec<OperatorExchange>,
    orphans: u64,
    report: Option<BlackBoxReport>,
}

fn wall_offset_ns() -> i128 {
    let mono = shield_rt::Clock::now_ns(&shield_rt::MonotonicClock);
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128);
    wall - i128::from(mono)
}

impl BlackBox {
    fn new(settings: Option<BlackBoxSettings>) -> BlackBox {
        BlackBox {
            report: settings.as_ref().map(|_| BlackBoxReport {
                cycles: 0,
                files: 0,
                bytes: 0,
                files_deleted: 0,
                last_file: None,
                end: EndInfo::default(),
                error: None,
            }),
            settings,
            writer: None,
            pending_exchange: None,
            pending_snapshot: None,
            exchanges: Vec::with_capacity(64),
            orphans: 0,
        }
    }

    fn fail(&mut self, e: impl std::fmt::Display) {
        tracing::error!("black box: {e}; recording stopped, the controller goes on");
        if let Some(r) = self.report.as_mut() {
            r.error = Some(e.to_string());
        }
        self.writer = None;
        self.settings = None;
    }

    /// The exchanges of executed cycle `k`.
    fn take_exchanges(&mut self, shared: &Shared, k: u64, wanted: u32) {
        self.exchanges.clear();
        while self.exchanges.len() < wanted as usize {
            let Some(x) = self
                .pending_exchange
                .take()
                .or_else(|| shared.operator_log.pop())
            else {
                break;
            };
            if x.executed < k {
                self.orphans += 1;
            } else if x.executed == k {
                self.exchanges.push(x);
            } else {
                self.pending_exchange = Some(x);
                break;
            }
        }
    }

    /// Write the snapshots taken after cycles up to `upto` (and return
    /// their slots).
    fn snapshots(&mut self, shared: &Shared, upto: u64) {
        loop {
            let Some(s) = self
                .pending_snapshot
                .take()
                .or_else(|| shared.snapshots.pop())
            else {
                return;
            };
            if s.after_executed > upto {
                self.pending_snapshot = Some(s);
                return;
            }
            if self.writer.is_none()
                && let Some(st) = self.settings.as_ref()
            {
                let mut info = st.info.clone();
                info.t0_ns = s.program.t0_ns();
                info.wall_offset_ns = wall_offset_ns();
                let run_id = crate::blackbox::writer::run_id(
                    (info.log_time(info.t0_ns) / 1_000_000_000).max(1),
                );
                match BlackBoxWriter::create(st.files.clone(), info, &run_id) {
                    Ok(w) => {
                        tracing::info!(dir = %st.files.dir.display(), run_id, "black box recording");
                        self.writer = Some(w);
                    }
                    Err(e) => self.fail(e),
                }
            }
            if let Some(w) = self.writer.as_mut()
                && let Err(e) = w.write_snapshot(&s)
            {
                self.fail(e);
            }
            let _ = shared.snapshot_slots.push(s);
        }
    }

    fn cycle(
        &mut self,
        shared: &Shared,
        f: &crate::blackbox::frame::CycleFrame,
        tel: &ControllerTelemetry,
    ) {
        let k = f.tick.executed;
        self.snapshots(shared, k.saturating_sub(1));
        self.take_exchanges(shared, k, f.tick.requests);
        if let Some(w) = self.writer.as_mut()
            && let Err(e) = w.write_cycle(f, &self.exchanges, tel)
        {
            self.fail(e);
        }
        self.snapshots(shared, k);
    }

    fn finish(mut self, shared: &Shared, cycles: u64, dropped: u64) -> Option<BlackBoxReport> {
        self.snapshots(shared, u64::MAX);
        let end = EndInfo {
            cycles,
            dropped_records: dropped,
            operator_log_dropped: shared.operator_log_dropped.load(Ordering::Relaxed)
                + self.orphans,
            snapshots_missed: shared.snapshots_missed.load(Ordering::Relaxed),
        };
        let mut report = self.report.take()?;
        report.end = end;
        if let Some(w) = self.writer.take() {
            report.cycles = w.cycles();
            let stats = w.stats();
            report.last_file = Some(stats.current_file.clone());
            match w.finish(&end) {
                Ok(st) => {
                    report.files = st.files_started;
                    report.bytes = st.bytes_written;
                    report.files_deleted = st.files_deleted;
                }
                Err(e) => {
                    tracing::error!("black box: {e}");
                    report.error = Some(e.to_string());
                }
            }
            if !end.complete() {
                tracing::warn!(
                    dropped_records = end.dropped_records,
                    operator_log_dropped = end.operator_log_dropped,
                    "black box: the recording is incomplete (the recorder fell behind)"
                );
            }
        }
        Some(report)
    }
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
            writeln!(w, "{CSV_HEADER},{RUN_CSV_EXTRA}").map_err(record_error(path))?;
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
    let mut blackbox = BlackBox::new(s.blackbox.clone());
    let mut dropped = 0u64;
    loop {
        let Some(frame) = shared.records.pop() else {
            if shared.finished.load(Ordering::Acquire) && shared.records.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
            continue;
        };
        let r = frame.record;
        dropped = r.timing.dropped_records;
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
        let tel = telemetry_of(
            &r,
            &out,
            &TelemetryContext {
                law: s.law,
                kb2: s.kb2,
                p_max_n: s.p_max_n,
                rt_flags: s.rt_flags.load(Ordering::Relaxed),
                safe_state_entries: entries,
                wake_latency_p99_ns: wake.percentile(99.0),
                wake_latency_max_ns: wake.max(),
                wake: frame.wake,
            },
        );
        if let Some((w, path)) = csv.as_mut() {
            line.clear();
            write_run_row(&tel, &mut line);
            line.push('\n');
            w.write_all(line.as_bytes()).map_err(record_error(path))?;
            rows += 1;
        }
        blackbox.cycle(&shared, &frame, &tel);
        if publisher.send_copy(tel).is_ok() {
            sent += 1;
        }
        report_last = Some(r);
    }
    if let Some((mut w, path)) = csv {
        w.flush().map_err(record_error(&path))?;
    }
    // Frames dropped after the last one that got through count too.
    let dropped = dropped.max(shared.records_dropped.load(Ordering::Acquire));
    let blackbox = blackbox.finish(&shared, records, dropped);
    Ok(RecorderReport {
        blackbox,
        metrics: acc.finish(entries),
        wake,
        compute,
        records,
        rows_written: rows,
        last: report_last,
        telemetry_sent: sent,
    })
}
