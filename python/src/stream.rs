//! `raptr.PoseStream`: live frame pairs in, the poses of the window ending at each out.

use std::sync::{Arc, Mutex};

use numpy::ndarray::ArrayView2;
use numpy::PyReadonlyArray2;
use pyo3::prelude::*;

use crate::errors::{forked, raise, OrRaise};
use crate::estimator::{infer_options, Estimator, SampleResult};

/// A stream of frame pairs from one pair of radars on a shared estimator: `push` adds a frame
/// and returns the poses of the window ending there (tracks continue across windows).
#[pyclass(frozen, module = "raptr._raptr")]
pub struct PoseStream {
    inner: Mutex<raptr::PoseStream>,
    pid: u32,
}

/// A frame's view as float32 `[D, L]`, borrowed.
fn frame<'py>(obj: &Bound<'py, PyAny>, view: &str) -> PyResult<PyReadonlyArray2<'py, f32>> {
    obj.extract::<PyReadonlyArray2<'py, f32>>().map_err(|_| {
        raise(
            "InputError",
            format!("the {view} frame must be a 2-D NumPy array of float32 [D, L]"),
            None,
        )
    })
}

#[pymethods]
impl PoseStream {
    /// A stream on `estimator`, reporting poses above `threshold`.
    #[new]
    #[pyo3(signature = (estimator, *, threshold=0.5, max_people=None, max_non_finite=0.5))]
    fn new(
        estimator: &Estimator,
        threshold: f32,
        max_people: Option<usize>,
        max_non_finite: f64,
    ) -> PyResult<Self> {
        let options = infer_options(threshold, max_people, max_non_finite, false)?;
        let inner = raptr::PoseStream::new(Arc::clone(estimator.get()?), options).or_raise()?;
        Ok(Self {
            inner: Mutex::new(inner),
            pid: std::process::id(),
        })
    }

    /// Adds frame `frame_id` (`hor` `[D, W]`, `ver` `[D, H]`, float32) and returns the result
    /// of the window ending at it (`frame_id` set). Ids increase; a gap starts a new window.
    fn push(
        &self,
        py: Python<'_>,
        frame_id: u64,
        hor: &Bound<'_, PyAny>,
        ver: &Bound<'_, PyAny>,
    ) -> PyResult<SampleResult> {
        if std::process::id() != self.pid {
            return Err(forked("PoseStream", self.pid));
        }
        let (hor, ver) = (frame(hor, "horizontal")?, frame(ver, "vertical")?);
        let (hor, ver): (ArrayView2<f32>, ArrayView2<f32>) = (hor.as_array(), ver.as_array());
        let window = py
            .detach(|| {
                let mut stream = self.inner.lock().unwrap_or_else(|p| p.into_inner());
                stream.push(frame_id, hor, ver)
            })
            .or_raise()?;
        SampleResult::new(py, window.outcome, Some(window.frame_id))
    }

    /// Forgets the window: the next frame starts a new recording (and new tracks).
    fn reset(&self) {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).reset();
    }
}
