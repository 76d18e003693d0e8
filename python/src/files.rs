//! Heatmap input files: `raptr.read_heatmaps` and the batch-by-batch `raptr.HeatmapReader`.

use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};

use numpy::{IntoPyArray, PyArray4};
use pyo3::prelude::*;

use raptr::input::{HeatmapReader as Reader, Heatmaps};
use raptr::Config;

use crate::errors::OrRaise;
use crate::estimator::Estimator;
use crate::pool::on_process_pool;

/// The config input files are checked against: the estimator's, or the bundled model's.
pub(crate) fn config_of(estimator: Option<&Estimator>) -> PyResult<Config> {
    match estimator {
        Some(e) => Ok(e.get()?.model().config().clone()),
        None => bundled_config(),
    }
}

/// The bundled model's config, read once a process. Reading the weight file converts its
/// tensors in parallel: on the process's own pool, as every load here.
fn bundled_config() -> PyResult<Config> {
    static CONFIG: OnceLock<Config> = OnceLock::new();
    if let Some(cfg) = CONFIG.get() {
        return Ok(cfg.clone());
    }
    let cfg = on_process_pool(|| Ok(raptr::bundled::weights()?.config)).or_raise()?;
    Ok(CONFIG.get_or_init(|| cfg).clone())
}

/// Two views as NumPy arrays.
type Views<'py> = (Bound<'py, PyArray4<f32>>, Bound<'py, PyArray4<f32>>);

fn to_arrays(py: Python<'_>, maps: Heatmaps) -> Views<'_> {
    (maps.hor.into_pyarray(py), maps.ver.into_pyarray(py))
}

/// The raw heatmaps of an input file (every format `raptr-infer` reads: `.npz` with `hor` and
/// `ver`, or MMVR's `hm_hori` and `hm_vert`), checked against `estimator`'s model (None: the
/// bundled one): `(hor [N, T, D, W], ver [N, T, D, H])`, float32.
#[pyfunction]
#[pyo3(signature = (path, estimator=None))]
pub fn read_heatmaps<'py>(
    py: Python<'py>,
    path: PathBuf,
    estimator: Option<PyRef<'py, Estimator>>,
) -> PyResult<Views<'py>> {
    let cfg = config_of(estimator.as_deref())?;
    let maps = py
        .detach(|| raptr::input::read_npz(&path, &cfg))
        .or_raise()?;
    Ok(to_arrays(py, maps))
}

/// The samples of an input file, `batch_size` at a time, decoded as they are read (memory
/// follows the batch, not the file): iterate for `(hor, ver)` pairs of `[B, T, D, L]`.
#[pyclass(module = "raptr._raptr")]
pub struct HeatmapReader {
    inner: Mutex<Reader>,
    batch_size: usize,
}

#[pymethods]
impl HeatmapReader {
    /// Opens `path` (its headers checked against `estimator`'s model; None: the bundled one).
    #[new]
    #[pyo3(signature = (path, estimator=None, *, batch_size=8))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        estimator: Option<PyRef<'_, Estimator>>,
        batch_size: usize,
    ) -> PyResult<Self> {
        raptr::input::check_batch_size(batch_size).or_raise()?;
        let cfg = config_of(estimator.as_deref())?;
        let reader = py.detach(|| Reader::open(&path, &cfg)).or_raise()?;
        Ok(Self {
            inner: Mutex::new(reader),
            batch_size,
        })
    }

    /// Number of samples in the file.
    fn __len__(&self) -> usize {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// The keys the views were read from (`("hor", "ver")` or MMVR's).
    #[getter]
    fn keys(&self) -> (String, String) {
        let reader = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let [h, v] = reader.keys();
        (h.to_string(), v.to_string())
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Views<'py>>> {
        let batch = py
            .detach(|| {
                let mut reader = self.inner.lock().unwrap_or_else(|p| p.into_inner());
                reader.next_batch(self.batch_size)
            })
            .or_raise()?;
        Ok(batch.map(|maps| to_arrays(py, maps)))
    }
}
