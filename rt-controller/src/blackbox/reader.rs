//! Reading a recording back as cycles and snapshots, from the start or from
//! the snapshot before a given time (the files' index: no scan from the
//! start).

use std::collections::VecDeque;
use std::path::Path;

use shield_protocol::{
    CdrError, ControllerTelemetry, OperatorRequest, OperatorResponse, PlantMeasurement,
    RecordedTick, ThrustCommand,
};
use shield_recording::{RawMessage, RecordingError, RecordingSet};

use super::frame::Snapshot;
use super::writer::{EndInfo, RunInfo, decode_snapshot};
use super::{Channel, META_END, META_RUN, TOPICS};

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum BlackBoxError {
    /// The files.
    #[error(transparent)]
    Files(#[from] RecordingError),
    /// The metadata is missing or from another format.
    #[error("{path}: {message}")]
    Metadata {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A message does not decode.
    #[error("{topic} at log time {log_time_ns}: {message}")]
    Decode {
        /// Its topic.
        topic: String,
        /// Its log time.
        log_time_ns: u64,
        /// What is wrong.
        message: String,
    },
}

/// One recorded cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedCycle {
    /// Log time of the cycle [ns since the epoch].
    pub log_time_ns: u64,
    /// The tick.
    pub tick: RecordedTick,
    /// The measurement as received.
    pub measurement: Option<PlantMeasurement>,
    /// Operator requests the cycle took.
    pub requests: Vec<OperatorRequest>,
    /// The command sent (None only in a cycle cut off by the end of a
    /// truncated file).
    pub command: Option<ThrustCommand>,
    /// The answers.
    pub responses: Vec<OperatorResponse>,
    /// The telemetry.
    pub telemetry: Option<ControllerTelemetry>,
}

impl RecordedCycle {
    /// Every message the tick announces is present.
    pub fn is_whole(&self) -> bool {
        self.command.is_some()
            && self.telemetry.is_some()
            && (self.tick.measurement != 0) == self.measurement.is_some()
            && self.requests.len() == self.tick.requests as usize
            && self.responses.len() == self.requests.len()
    }
}

/// An item of a recording, in the order written.
#[derive(Debug, Clone)]
pub enum Item {
    /// A cycle.
    Cycle(Box<RecordedCycle>),
    /// A snapshot of the program after a cycle.
    Snapshot(Box<Snapshot>),
}

/// An opened recording: one run's files.
#[derive(Debug)]
pub struct Recording {
    /// The files.
    pub set: RecordingSet,
    /// The run (from the first file).
    pub info: RunInfo,
    /// The end record, if the recording was finished.
    pub end: Option<EndInfo>,
}

impl Recording {
    /// A file or a directory of one run's files.
    pub fn open(path: &Path) -> Result<Recording, BlackBoxError> {
        Self::from_set(path, RecordingSet::open(path)?)
    }

    /// Run `run_id`'s files in a directory that holds several runs (the
    /// service starts a run at every start).
    pub fn open_run(dir: &Path, run_id: &str) -> Result<Recording, BlackBoxError> {
        Self::from_set(dir, RecordingSet::open_run(dir, run_id)?)
    }

    fn from_set(path: &Path, set: RecordingSet) -> Result<Recording, BlackBoxError> {
        let meta_err = |message: String| BlackBoxError::Metadata {
            path: path.display().to_string(),
            message,
        };
        let first = set
            .files
            .first()
            .ok_or_else(|| meta_err("no recording files".into()))?;
        let run = first
            .metadata
            .iter()
            .find(|(n, _)| n == META_RUN)
            .ok_or_else(|| meta_err(format!("no {META_RUN} metadata")))?;
        let info = RunInfo::from_map(&run.1).map_err(|e| meta_err(e.to_string()))?;
        let end = set
            .files
            .last()
            .and_then(|f| f.metadata.iter().find(|(n, _)| n == META_END))
            .map(|(_, m)| EndInfo::from_map(m));
        Ok(Recording { set, info, end })
    }

    /// Every item from the start.
    pub fn items(&self) -> Items<'_> {
        Items::new(Box::new(self.set.messages()))
    }

    /// Items from the last snapshot at or before controller time `t_s` (or
    /// from the start when there is none), through the files' index.
    pub fn items_from(&self, t_s: f64) -> Result<Items<'_>, BlackBoxError> {
        let lt = self.info.log_time_of_t(t_s);
        match self
            .set
            .latest_at_or_before(TOPICS[Channel::Snapshot as usize], lt)?
        {
            Some(at) => Ok(Items::new(Box::new(self.set.messages_from(at)))),
            None => Ok(self.items()),
        }
    }

    /// How far through `from_s..to_s` (controller time, the recording's
    /// span where open) controller time `t_s` is, in [0, 1]: the progress of
    /// a replay or an export.
    pub fn fraction_at(&self, t_s: f64, from_s: Option<f64>, to_s: Option<f64>) -> f64 {
        let (a, b) = self
            .set
            .time_range()
            .map_or((0.0, 0.0), |(a, b)| (self.t_of(a), self.t_of(b)));
        let (a, b) = (from_s.map_or(a, |f| f.max(a)), to_s.map_or(b, |t| t.min(b)));
        if b > a {
            ((t_s - a) / (b - a)).clamp(0.0, 1.0)
        } else {
            0.0
        }
    }

    /// Controller time [s] of a log time.
    pub fn t_of(&self, log_time_ns: u64) -> f64 {
        (self.info.deadline_of(log_time_ns) as f64 - self.info.t0_ns as f64) * 1e-9
    }
}

type RawIter<'a> = Box<dyn Iterator<Item = Result<RawMessage, RecordingError>> + 'a>;

/// Items of a recording, grouped into cycles.
pub struct Items<'a> {
    raw: RawIter<'a>,
    pending: Option<Box<RecordedCycle>>,
    out: VecDeque<Result<Item, BlackBoxError>>,
    done: bool,
}

impl std::fmt::Debug for Items<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Items").field("done", &self.done).finish()
    }
}

fn decode<T>(m: &RawMessage, f: impl Fn(&[u8]) -> Result<T, CdrError>) -> Result<T, BlackBoxError> {
    f(&m.data).map_err(|e| BlackBoxError::Decode {
        topic: m.topic.to_string(),
        log_time_ns: m.log_time_ns,
        message: e.to_string(),
    })
}

impl<'a> Items<'a> {
    fn new(raw: RawIter<'a>) -> Items<'a> {
        Items {
            raw,
            pending: None,
            out: VecDeque::new(),
            done: false,
        }
    }

    fn flush(&mut self) {
        if let Some(c) = self.pending.take() {
            self.out.push_back(Ok(Item::Cycle(c)));
        }
    }

    fn take(&mut self, m: RawMessage) -> Result<(), BlackBoxError> {
        let Some(ch) = Channel::of_topic(&m.topic) else {
            return Ok(()); // a channel of a later version: ignored
        };
        if ch == Channel::Tick {
            self.flush();
            self.pending = Some(Box::new(RecordedCycle {
                log_time_ns: m.log_time_ns,
                tick: decode(&m, RecordedTick::decode_cdr)?,
                measurement: None,
                requests: Vec::new(),
                command: None,
                responses: Vec::new(),
                telemetry: None,
            }));
            return Ok(());
        }
        if ch == Channel::Snapshot {
            self.flush();
            let s = decode_snapshot(&m.data).map_err(|e| BlackBoxError::Decode {
                topic: m.topic.to_string(),
                log_time_ns: m.log_time_ns,
                message: e.to_string(),
            })?;
            self.out.push_back(Ok(Item::Snapshot(Box::new(s))));
            return Ok(());
        }
        // A message of a cycle whose tick came before the start of reading.
        let Some(c) = self.pending.as_mut() else {
            return Ok(());
        };
        if c.log_time_ns != m.log_time_ns {
            return Err(BlackBoxError::Decode {
                topic: m.topic.to_string(),
                log_time_ns: m.log_time_ns,
                message: format!("outside its cycle (tick at {})", c.log_time_ns),
            });
        }
        match ch {
            Channel::Measurement => c.measurement = Some(decode(&m, PlantMeasurement::decode_cdr)?),
            Channel::Request => c.requests.push(decode(&m, OperatorRequest::decode_cdr)?),
            Channel::Command => c.command = Some(decode(&m, ThrustCommand::decode_cdr)?),
            Channel::Response => c.responses.push(decode(&m, OperatorResponse::decode_cdr)?),
            Channel::Telemetry => c.telemetry = Some(decode(&m, ControllerTelemetry::decode_cdr)?),
            Channel::Tick | Channel::Snapshot => {}
        }
        Ok(())
    }
}

impl Iterator for Items<'_> {
    type Item = Result<Item, BlackBoxError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(x) = self.out.pop_front() {
                return Some(x);
            }
            if self.done {
                return None;
            }
            match self.raw.next() {
                Some(Ok(m)) => {
                    if let Err(e) = self.take(m) {
                        self.out.push_back(Err(e));
                    }
                }
                Some(Err(e)) => {
                    self.flush();
                    self.out.push_back(Err(e.into()));
                    self.done = true;
                }
                None => {
                    self.flush();
                    self.done = true;
                }
            }
        }
    }
}
