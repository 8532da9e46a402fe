//! The crate's error type. Every variant names the file (or directory) it is about.

use std::path::PathBuf;

/// Error of a recording operation; its message always starts with the path concerned.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// An I/O operation on a file or directory failed.
    #[error("{}: {action}: {source}", path.display())]
    Io {
        /// File or directory.
        path: PathBuf,
        /// What was being done, e.g. "create", "read", "delete".
        action: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library refused or failed an operation.
    #[error("{}: MCAP {action}: {source}", path.display())]
    Mcap {
        /// File concerned.
        path: PathBuf,
        /// What was being done, e.g. "write message".
        action: &'static str,
        /// The MCAP error.
        #[source]
        source: mcap::McapError,
    },
    /// The file's content is damaged (in a complete file), or is not MCAP at all.
    #[error("{}: corrupt at byte {offset}: {reason}", path.display())]
    Corrupt {
        /// File concerned.
        path: PathBuf,
        /// Byte offset of the damaged record.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
    /// A [`WriterConfig`](crate::WriterConfig) value, prefix or run id is unusable.
    #[error("{}: invalid recording configuration: {reason}", path.display())]
    Config {
        /// The recording directory.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// `write` was given a channel index outside the `channels` slice.
    #[error("{}: channel index {channel} out of range ({count} channels)", path.display())]
    UnknownChannel {
        /// The file being written.
        path: PathBuf,
        /// The index given.
        channel: usize,
        /// Number of channels.
        count: usize,
    },
    /// A directory holds no `*.mcap` file (of the requested run).
    #[error("{}: no recording files (*.mcap)", path.display())]
    NoFiles {
        /// The directory.
        path: PathBuf,
    },
    /// A directory holds the files of several runs and no run was chosen.
    #[error(
        "{}: holds several recording runs ({}); choose one (shield-workbench replay/export --run ID)",
        path.display(),
        runs.join(", ")
    )]
    SeveralRuns {
        /// The directory.
        path: PathBuf,
        /// The run ids found, sorted.
        runs: Vec<String>,
    },
    /// The requested run has no file in the directory.
    #[error("{}: no files of run {run_id:?} (runs present: {})", path.display(), runs.join(", "))]
    NoSuchRun {
        /// The directory.
        path: PathBuf,
        /// The run requested.
        run_id: String,
        /// The run ids found, sorted.
        runs: Vec<String>,
    },
    /// The writer has no open file because an earlier rotation failed.
    #[error("{}: recording writer has no open file after an earlier failure", path.display())]
    NoOpenFile {
        /// The last file the writer worked on.
        path: PathBuf,
    },
}

impl RecordingError {
    pub(crate) fn io(
        path: impl Into<PathBuf>,
        action: &'static str,
        source: std::io::Error,
    ) -> Self {
        RecordingError::Io {
            path: path.into(),
            action,
            source,
        }
    }

    pub(crate) fn mcap(
        path: impl Into<PathBuf>,
        action: &'static str,
        source: mcap::McapError,
    ) -> Self {
        RecordingError::Mcap {
            path: path.into(),
            action,
            source,
        }
    }

    pub(crate) fn corrupt(
        path: impl Into<PathBuf>,
        offset: u64,
        reason: impl Into<String>,
    ) -> Self {
        RecordingError::Corrupt {
            path: path.into(),
            offset,
            reason: reason.into(),
        }
    }
}
