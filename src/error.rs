//! The library's typed errors.

use std::path::PathBuf;

/// Everything that can go wrong in raptr; each variant says what and where. New variants may
/// come: match with a wildcard arm.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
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
    /// An inference option is out of its range.
    #[error("options: {0}")]
    Options(String),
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
    /// An evaluation's parts do not belong together: predictions of another dataset, shard
    /// reports of other runs, a model whose joints are not the dataset's.
    #[error("evaluation: {0}")]
    Evaluation(String),
    /// One sample failed and stopped the run (an evaluation without `skip_bad`).
    #[error("{sample}: {error}")]
    Sample {
        /// The sample's name.
        sample: String,
        /// Why it failed.
        error: SampleError,
    },
    /// The caller's progress callback stopped the run.
    #[error("cancelled")]
    Cancelled,
    /// A figure could not be drawn.
    #[error("render: {0}")]
    Render(String),
    /// A tensor operation failed (a bug, or an input that slipped past the checks): the
    /// tensor library's message.
    #[error("tensor operation: {0}")]
    Tensor(String),
}

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Tensor(e.to_string())
    }
}

/// `Result` with raptr's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// Why one sample has no poses. A failed sample never fails its batch: the batch's other
/// samples keep their results. Reports carry it as `{"kind": ..., "message": ...}` in place of
/// the sample's poses (README.md, "Failed samples").
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, thiserror::Error)]
#[error("{message}")]
pub struct SampleError {
    /// What kind of failure, for programs.
    pub kind: SampleErrorKind,
    /// What is wrong, for people: names the view, the file or the value.
    pub message: String,
}

/// The kinds of [`SampleError`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum SampleErrorKind {
    /// Too many of a view's values are not finite after the log
    /// ([`crate::InferOptions::max_non_finite`]).
    NonFiniteInput,
    /// One frame of a view is unusable although the view as a whole is not: more of its values
    /// than [`crate::InferOptions::max_non_finite`] are not finite after the log, or it is
    /// constant (a dropped frame). The message names the view and the frame.
    BadFrame,
    /// The model's output for the sample is not finite.
    NonFiniteOutput,
    /// The sample could not be read: a missing or malformed file or label.
    Unreadable,
}

impl SampleError {
    /// A failure of `kind` described by `message`.
    pub fn new(kind: SampleErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
        }
    }
}

/// A kernel's shape error in a forward pass: the input does not fit the model (the check
/// before the kernel missed it), named with the block that ran it.
pub(crate) fn at_run(block: &str) -> impl Fn(raptr_kernels::ShapeError) -> Error + '_ {
    move |e| Error::Input(format!("{block}: {e}"))
}

/// A config error that names the file the config came from (other errors unchanged).
pub(crate) fn config_of(path: &std::path::Path) -> impl Fn(Error) -> Error + '_ {
    move |e| match e {
        Error::Config(m) => Error::Config(format!("in {}: {m}", path.display())),
        other => other,
    }
}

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
