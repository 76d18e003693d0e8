//! The library's errors as the exceptions of `raptr/errors.py` (one class per kind).

use pyo3::prelude::*;

/// `e` as the Python exception of its kind.
pub fn to_py(e: raptr::Error) -> PyErr {
    let class = match &e {
        raptr::Error::Config(_) => "ConfigError",
        raptr::Error::Weights { .. } => "WeightsError",
        raptr::Error::Input(_) => "InputError",
        raptr::Error::Options(_) => "OptionsError",
        raptr::Error::Calibration(_) => "CalibrationError",
        raptr::Error::Io { .. } => "FileError",
        raptr::Error::Evaluation(_) => "EvaluationError",
        raptr::Error::Sample { .. } => "SampleFailedError",
        raptr::Error::Cancelled => "CancelledError",
        raptr::Error::Render(_) => "RenderError",
        _ => "TensorError",
    };
    let filename = match &e {
        raptr::Error::Io { path, .. } => Some(path.display().to_string()),
        _ => None,
    };
    raise(class, e.to_string(), filename)
}

/// The error of using an object made by process `pid` in a process forked from it.
pub fn forked(what: &str, pid: u32) -> PyErr {
    raise(
        "ForkError",
        format!(
            "this {what} was made in process {pid}, before a fork: its worker threads do not \
             exist in this process ({}); make a new one here, or start processes with the \
             'spawn' or 'forkserver' method",
            std::process::id()
        ),
        None,
    )
}

/// An exception of class `class` of `raptr.errors` (an `OSError` one with its `filename`).
pub fn raise(class: &str, message: String, filename: Option<String>) -> PyErr {
    Python::attach(|py| {
        let made = py
            .import("raptr.errors")
            .and_then(|m| m.getattr(class))
            .and_then(|cls| cls.call1((message,)));
        match made {
            Ok(err) => {
                if let Some(name) = filename {
                    if let Err(e) = err.setattr("filename", name) {
                        return e;
                    }
                }
                PyErr::from_value(err)
            }
            Err(e) => e,
        }
    })
}

/// `Result` of the library, its error raised as its exception.
pub trait OrRaise<T> {
    /// The value, or the error as a Python exception.
    fn or_raise(self) -> PyResult<T>;
}

impl<T> OrRaise<T> for raptr::Result<T> {
    fn or_raise(self) -> PyResult<T> {
        self.map_err(to_py)
    }
}
