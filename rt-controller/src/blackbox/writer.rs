//! Writing a recording: the run's metadata at the start of every file, one
//! group of messages per cycle, snapshots (where files rotate), and the
//! end record that says whether the recording is complete.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use shield_config::RecordingConfig;
use shield_program::ControllerProgram;
use shield_protocol::{ControllerTelemetry, SCHEMA_VERSION};
use shield_recording::{Compression, RecordingError, RecordingWriter, WriterConfig, WriterStats};

use super::frame::{CycleFrame, OperatorExchange, Snapshot};
use super::{Channel, META_END, META_RUN, RECORDING_FORMAT, channels};

/// What every file says about the run it belongs to.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInfo {
    /// "run" (the service) or "simulate".
    pub kind: String,
    /// `rt-controller` version that wrote it.
    pub software_version: String,
    /// Where the configuration came from.
    pub config_source: String,
    /// The configuration file's text.
    pub config_toml: String,
    /// A simulation's scenario overlaid on it (TOML; empty for the service).
    pub scenario_toml: String,
    /// Start of the schedule [ns, monotonic]: controller time zero.
    pub t0_ns: u64,
    /// Wall clock minus monotonic clock at the start [ns]: log times are
    /// deadlines on the wall clock.
    pub wall_offset_ns: i128,
    /// Controller period [ns].
    pub period_ns: u64,
    /// The law's name.
    pub law: String,
    /// Host name.
    pub host: String,
}

/// Why a file's run metadata cannot be read by this build.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RunInfoError {
    /// A key is missing.
    #[error("metadata {} lacks {key}", META_RUN)]
    Missing {
        /// The key.
        key: String,
    },
    /// A number does not parse.
    #[error("metadata {}.{key} = {value:?} is not a number", META_RUN)]
    NotANumber {
        /// The key.
        key: String,
        /// Its value as written.
        value: String,
    },
    /// Another recording format.
    #[error(
        "recording format {found}, this build reads format {}",
        RECORDING_FORMAT
    )]
    Format {
        /// The file's format.
        found: u32,
    },
    /// Another message schema.
    #[error(
        "recorded with message schema {found}, this build speaks schema {}",
        SCHEMA_VERSION
    )]
    Schema {
        /// The file's schema.
        found: u32,
    },
}

/// Why a snapshot of the controller program cannot be encoded or decoded.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// The bytes (postcard).
    #[error("snapshot: {0}")]
    Bytes(#[from] postcard::Error),
    /// Another snapshot format.
    #[error("snapshot format {found}, this build reads {}", RECORDING_FORMAT)]
    Format {
        /// The snapshot's format.
        found: u32,
    },
}

fn get<'a>(m: &'a BTreeMap<String, String>, k: &str) -> Result<&'a str, RunInfoError> {
    m.get(k)
        .map(String::as_str)
        .ok_or_else(|| RunInfoError::Missing { key: k.to_string() })
}

fn parse<T: std::str::FromStr>(m: &BTreeMap<String, String>, k: &str) -> Result<T, RunInfoError> {
    let v = get(m, k)?;
    v.parse().map_err(|_| RunInfoError::NotANumber {
        key: k.to_string(),
        value: v.to_string(),
    })
}

impl RunInfo {
    /// The metadata record.
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("format", RECORDING_FORMAT.to_string());
        put("schema_version", SCHEMA_VERSION.to_string());
        put("kind", self.kind.clone());
        put("software_version", self.software_version.clone());
        put("config_source", self.config_source.clone());
        put("config_toml", self.config_toml.clone());
        if !self.scenario_toml.is_empty() {
            put("scenario_toml", self.scenario_toml.clone());
        }
        put("t0_ns", self.t0_ns.to_string());
        put("wall_offset_ns", self.wall_offset_ns.to_string());
        put("period_ns", self.period_ns.to_string());
        put("law", self.law.clone());
        put("host", self.host.clone());
        m
    }

    /// Read it back; refuses another recording format or wire schema.
    pub fn from_map(m: &BTreeMap<String, String>) -> Result<RunInfo, RunInfoError> {
        let format: u32 = parse(m, "format")?;
        if format != RECORDING_FORMAT {
            return Err(RunInfoError::Format { found: format });
        }
        let schema: u32 = parse(m, "schema_version")?;
        if schema != SCHEMA_VERSION {
            return Err(RunInfoError::Schema { found: schema });
        }
        Ok(RunInfo {
            kind: get(m, "kind")?.to_string(),
            software_version: get(m, "software_version")?.to_string(),
            config_source: get(m, "config_source")?.to_string(),
            config_toml: get(m, "config_toml")?.to_string(),
            scenario_toml: m.get("scenario_toml").cloned().unwrap_or_default(),
            t0_ns: parse(m, "t0_ns")?,
            wall_offset_ns: parse(m, "wall_offset_ns")?,
            period_ns: parse(m, "period_ns")?,
            law: get(m, "law")?.to_string(),
            host: get(m, "host")?.to_string(),
        })
    }

    /// The log time of a cycle with this deadline [ns since the epoch].
    pub fn log_time(&self, deadline_ns: u64) -> u64 {
        (i128::from(deadline_ns) + self.wall_offset_ns).clamp(0, i128::from(u64::MAX)) as u64
    }

    /// The deadline [ns, monotonic] of a log time.
    pub fn deadline_of(&self, log_time_ns: u64) -> u64 {
        (i128::from(log_time_ns) - self.wall_offset_ns).clamp(0, i128::from(u64::MAX)) as u64
    }

    /// Log time of controller time `t_s`.
    pub fn log_time_of_t(&self, t_s: f64) -> u64 {
        let deadline = self.t0_ns as f64 + t_s.max(0.0) * 1e9;
        self.log_time(deadline.min(u64::MAX as f64) as u64)
    }
}

/// How a recording ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EndInfo {
    /// Cycles recorded.
    pub cycles: u64,
    /// Cycle frames the full queue dropped.
    pub dropped_records: u64,
    /// Operator exchanges the full queue dropped.
    pub operator_log_dropped: u64,
    /// Snapshots not taken (no free slot).
    pub snapshots_missed: u64,
}

impl EndInfo {
    /// Nothing was lost.
    pub fn complete(&self) -> bool {
        self.dropped_records == 0 && self.operator_log_dropped == 0
    }

    /// The metadata record.
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("cycles".into(), self.cycles.to_string());
        m.insert("dropped_records".into(), self.dropped_records.to_string());
        m.insert(
            "operator_log_dropped".into(),
            self.operator_log_dropped.to_string(),
        );
        m.insert("snapshots_missed".into(), self.snapshots_missed.to_string());
        m.insert("complete".into(), self.complete().to_string());
        m
    }

    /// Read it back (missing keys read as 0).
    pub fn from_map(m: &BTreeMap<String, String>) -> EndInfo {
        let n = |k: &str| m.get(k).and_then(|v| v.parse().ok()).unwrap_or(0);
        EndInfo {
            cycles: n("cycles"),
            dropped_records: n("dropped_records"),
            operator_log_dropped: n("operator_log_dropped"),
            snapshots_missed: n("snapshots_missed"),
        }
    }
}

/// A snapshot on the wire (postcard).
#[derive(Serialize)]
struct SnapshotRef<'a> {
    format: u32,
    after_executed: u64,
    index: u64,
    deadline_ns: u64,
    program: &'a ControllerProgram,
}

#[derive(Deserialize)]
struct SnapshotOwned {
    format: u32,
    after_executed: u64,
    index: u64,
    deadline_ns: u64,
    program: ControllerProgram,
}

/// Encode a snapshot.
pub fn encode_snapshot(s: &Snapshot, out: Vec<u8>) -> Result<Vec<u8>, SnapshotError> {
    postcard::to_extend(
        &SnapshotRef {
            format: RECORDING_FORMAT,
            after_executed: s.after_executed,
            index: s.index,
            deadline_ns: s.deadline_ns,
            program: &s.program,
        },
        out,
    )
    .map_err(SnapshotError::from)
}

/// Decode a snapshot.
pub fn decode_snapshot(b: &[u8]) -> Result<Snapshot, SnapshotError> {
    let s: SnapshotOwned = postcard::from_bytes(b)?;
    if s.format != RECORDING_FORMAT {
        return Err(SnapshotError::Format { found: s.format });
    }
    Ok(Snapshot {
        after_executed: s.after_executed,
        index: s.index,
        deadline_ns: s.deadline_ns,
        program: s.program,
    })
}

/// The file layer's settings from `[recording]`, writing into `dir`.
pub fn writer_config(rc: &RecordingConfig, dir: &Path, file_prefix: &str) -> WriterConfig {
    WriterConfig {
        dir: dir.to_path_buf(),
        file_prefix: file_prefix.to_string(),
        compression: match rc.compression.as_str() {
            "lz4" => Compression::Lz4,
            "none" => Compression::None,
            _ => Compression::Zstd,
        },
        chunk_bytes: 1 << 20,
        chunk_max_ns: (rc.chunk_max_s * 1e9) as u64,
        max_file_bytes: rc.max_file_bytes,
        max_file_ns: (rc.max_file_s * 1e9) as u64,
        disk_budget_bytes: rc.disk_budget_bytes,
        retention_ns: rc.retention_s.map(|s| (s * 1e9) as u64),
        fsync: rc.fsync,
    }
}

/// A run id from the wall clock and the process: `YYYYMMDDTHHMMSSZ-pid`,
/// and `-n` for the n-th further recording this process starts.
pub fn run_id(wall_unix_s: u64) -> String {
    static STARTED: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = STARTED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let days = (wall_unix_s / 86_400) as i64;
    let secs = wall_unix_s % 86_400;
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    let mut id = format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z-{}",
        secs / 3600,
        secs / 60 % 60,
        secs % 60,
        std::process::id()
    );
    if n > 0 {
        id.push_str(&format!("-{n}"));
    }
    id
}

/// Writes one recording (a run's files).
#[derive(Debug)]
pub struct BlackBoxWriter {
    w: RecordingWriter,
    info: RunInfo,
    buf: Vec<u8>,
    cycles: u64,
}

impl BlackBoxWriter {
    /// Start file 0 of a recording.
    pub fn create(
        cfg: WriterConfig,
        info: RunInfo,
        run_id: &str,
    ) -> Result<BlackBoxWriter, RecordingError> {
        let meta = vec![(META_RUN.to_string(), info.to_map())];
        let w = RecordingWriter::create(cfg, &channels(), &meta, run_id)?;
        Ok(BlackBoxWriter {
            w,
            info,
            buf: Vec::with_capacity(1024),
            cycles: 0,
        })
    }

    /// The run's metadata.
    pub fn info(&self) -> &RunInfo {
        &self.info
    }

    fn put(&mut self, ch: Channel, log_time: u64, publish: u64) -> Result<(), RecordingError> {
        self.w.write(ch as usize, log_time, publish, &self.buf)
    }

    /// One cycle: its tick, the measurement received, the requests, the
    /// command, the answers and the telemetry, all at the cycle's log time.
    pub fn write_cycle(
        &mut self,
        f: &CycleFrame,
        exchanges: &[OperatorExchange],
        telemetry: &ControllerTelemetry,
    ) -> Result<(), RecordingError> {
        let lt = self.info.log_time(f.tick.deadline_ns);
        self.buf.clear();
        f.tick.encode_cdr(&mut self.buf);
        self.put(Channel::Tick, lt, f.tick.now_ns)?;
        if let Some(m) = &f.received {
            self.buf.clear();
            m.encode_cdr(&mut self.buf);
            self.put(Channel::Measurement, lt, m.t_valid_ns)?;
        }
        for x in exchanges {
            self.buf.clear();
            x.request.encode_cdr(&mut self.buf);
            self.put(Channel::Request, lt, x.request.t_valid_ns)?;
        }
        self.buf.clear();
        f.command.encode_cdr(&mut self.buf);
        self.put(Channel::Command, lt, f.command.t_valid_ns)?;
        for x in exchanges {
            self.buf.clear();
            x.response.encode_cdr(&mut self.buf);
            self.put(Channel::Response, lt, x.response.t_valid_ns)?;
        }
        self.buf.clear();
        telemetry.encode_cdr(&mut self.buf);
        self.put(Channel::Telemetry, lt, telemetry.t_valid_ns)?;
        self.cycles += 1;
        Ok(())
    }

    /// A snapshot; the file rotates here when it is due, so every file
    /// starts with one.
    pub fn write_snapshot(&mut self, s: &Snapshot) -> Result<(), RecordingError> {
        if self.w.rotation_due() {
            self.w.rotate()?;
        }
        let lt = self.info.log_time(s.deadline_ns);
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        match encode_snapshot(s, buf) {
            Ok(b) => self.buf = b,
            Err(e) => {
                tracing::error!("{e}");
                return Ok(());
            }
        }
        let r = self.put(Channel::Snapshot, lt, s.deadline_ns);
        self.buf.clear();
        r
    }

    /// The file layer's counters.
    pub fn stats(&self) -> WriterStats {
        self.w.stats()
    }

    /// Cycles written.
    pub fn cycles(&self) -> u64 {
        self.cycles
    }

    /// Write the end record and finish the current file.
    pub fn finish(mut self, end: &EndInfo) -> Result<WriterStats, RecordingError> {
        self.w.write_metadata(META_END, &end.to_map())?;
        self.w.finish()
    }
}
