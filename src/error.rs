//! The library's typed errors.

use std::path::PathBuf;

/// Everything that can go wrong in raptr; each variant says what and where.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A config key is missing, mistyped or inconsistent with another.
    #[error("config: {0}")]
    Config(String),
    /// A weight file does not match its config: every offending tensor is listed.
    #[error("weights {path}: {}", problems.join("; "))]
    Weights {
        /// The weight file.
        path: PathBuf,
        /// One line per missing, unexpected or mis-shaped tensor, or other defect.
        problems: Vec<String>,
    },
    /// An input tensor has the wrong shape or values.
    #[error("input: {0}")]
    Input(String),
    /// A calibration file is missing a value or has an unusable one.
    #[error("calibration: {0}")]
    Calibration(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// A tensor operation failed (a bug, or an input that slipped past the checks).
    #[error("tensor operation: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// `Result` with raptr's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// `Ok` when `path` is a regular file; else the I/O error that names it.
pub(crate) fn require_file(path: &std::path::Path) -> Result<()> {
    if path.is_file() {
        return Ok(());
    }
    let source = std::fs::metadata(path)
        .err()
        .unwrap_or_else(|| std::io::Error::other("not a regular file"));
    Err(Error::Io {
        path: path.to_path_buf(),
        source,
    })
}
