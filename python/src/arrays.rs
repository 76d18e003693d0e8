//! NumPy arrays in and out. Heatmaps of float32 are read where they lie (any strides); float64
//! and float16 are converted to float32 once.

use numpy::ndarray::{ArrayD, ArrayView4, Axis};
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::raise;

/// One view's heatmaps, as the caller gave them.
pub enum Maps<'py> {
    /// The caller's float32 array, borrowed (read in place).
    Borrowed(PyReadonlyArrayDyn<'py, f32>),
    /// A float64 or float16 array converted to float32.
    Converted(ArrayD<f32>),
}

impl<'py> Maps<'py> {
    /// The heatmaps of `view` (`"horizontal"`, `"vertical"`) from `obj`: a NumPy array of
    /// float32, float64 or float16, `[T, D, L]` (one sample) or `[B, T, D, L]`.
    pub fn from_py(obj: &Bound<'py, PyAny>, view: &str) -> PyResult<Self> {
        let maps = if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'py, f32>>() {
            Maps::Borrowed(a)
        } else if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'py, f64>>() {
            Maps::Converted(a.as_array().mapv(|v| v as f32))
        } else if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'py, half::f16>>() {
            Maps::Converted(a.as_array().mapv(f32::from))
        } else {
            let what = match obj.getattr("dtype") {
                Ok(dtype) => format!("an array of {dtype}"),
                Err(_) => format!("a {}", obj.get_type().name()?),
            };
            return Err(input_error(format!(
                "the {view} view must be a NumPy array of float32, float64 or float16 \
                 (native byte order), not {what}"
            )));
        };
        let ndim = maps.shape().len();
        if ndim != 3 && ndim != 4 {
            return Err(input_error(format!(
                "the {view} view has {ndim} dimensions {:?}: heatmaps are [T, D, L] (one \
                 sample) or [B, T, D, L]",
                maps.shape()
            )));
        }
        Ok(maps)
    }

    /// The array's shape.
    pub fn shape(&self) -> Vec<usize> {
        match self {
            Maps::Borrowed(a) => a.shape().to_vec(),
            Maps::Converted(a) => a.shape().to_vec(),
        }
    }

    /// The maps as `[B, T, D, L]` (a `[T, D, L]` sample as a batch of one), without a copy.
    pub fn view4(&self) -> ArrayView4<'_, f32> {
        let view = match self {
            Maps::Borrowed(a) => a.as_array(),
            Maps::Converted(a) => a.view(),
        };
        let view = if view.ndim() == 3 {
            view.insert_axis(Axis(0))
        } else {
            view
        };
        view.into_dimensionality()
            .expect("from_py admits 3 and 4 dimensions only")
    }
}

/// An `InputError` with `message`.
pub fn input_error(message: String) -> PyErr {
    raise("InputError", message, None)
}
