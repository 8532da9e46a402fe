//! Why the workbench's files (runs, figures, tables, what-ifs) could not be
//! written.

use std::path::{Path, PathBuf};

/// A run's files could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// Creating or writing a file or directory failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A figure could not be drawn.
    #[error("{}: cannot render: {message}", path.display())]
    Plot {
        /// The PNG file.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
    /// A summary could not be encoded.
    #[error("cannot encode JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// A black-box recording could not be written.
    #[error("black box: {0}")]
    Recording(#[from] shield_recording::RecordingError),
}

impl OutputError {
    /// The error for an I/O failure on `path`.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + use<> {
        let path = path.to_path_buf();
        move |source| OutputError::Io { path, source }
    }

    /// The error for a drawing failure on `path`.
    pub fn plot<E: std::fmt::Display>(path: &Path) -> impl FnOnce(E) -> OutputError + use<E> {
        let path = path.to_path_buf();
        move |e| OutputError::Plot {
            path,
            message: e.to_string(),
        }
    }
}
