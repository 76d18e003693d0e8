//! `raptr.Estimator`: a model with its calibration, and the results of its inference.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use numpy::ndarray::{Array2, Array4};
use numpy::{IntoPyArray, PyArray2, PyArray4};
use pyo3::prelude::*;

use raptr::report::WeightsInfo;
use raptr::{bundled, Calibration, Config, InferOptions, KernelPath, LoadOptions, Model};

use crate::arrays::Maps;
use crate::errors::{forked, raise, OrRaise};
use crate::pool::{default_threads, on_process_pool};

/// A RAPTR model with its calibration: load once, infer many times, from any number of Python
/// threads. Every call runs on the estimator's own pool of worker threads, with the GIL released.
#[pyclass(frozen, module = "raptr._raptr")]
pub struct Estimator {
    pub(crate) inner: Arc<raptr::Estimator>,
    pub(crate) weights: WeightsInfo,
    /// The process that made it: its worker threads exist only there.
    pid: u32,
}

impl Estimator {
    /// The library's estimator, refused in a process forked after it was made.
    pub(crate) fn get(&self) -> PyResult<&Arc<raptr::Estimator>> {
        if std::process::id() != self.pid {
            return Err(forked("Estimator", self.pid));
        }
        Ok(&self.inner)
    }
}

/// Load options from keyword arguments: `kernels` by name (None: $RAPTR_KERNELS or the
/// fastest), a pool of `threads` workers (None: one per CPU), checked by the library.
fn load_options(kernels: Option<String>, threads: Option<usize>) -> PyResult<LoadOptions> {
    let kernels = match &kernels {
        Some(name) => KernelPath::from_name(name),
        None => KernelPath::from_env(),
    }
    .map_err(|e| raise("OptionsError", format!("kernels: {e}"), None))?;
    let threads = threads.unwrap_or_else(default_threads);
    let options = LoadOptions {
        kernels,
        threads: Some(threads),
    };
    options.validate().or_raise()?;
    Ok(options)
}

/// Inference options from keyword arguments, checked by the library.
pub(crate) fn infer_options(
    threshold: f32,
    max_people: Option<usize>,
    max_non_finite: f64,
    initial_poses: bool,
) -> PyResult<InferOptions> {
    let options = InferOptions {
        threshold,
        max_people,
        initial_poses,
        max_non_finite,
    };
    options.validate().or_raise()?;
    Ok(options)
}

/// A JSON-serialisable value as the Python object `json.loads` makes of it.
pub(crate) fn to_python<'py>(
    py: Python<'py>,
    value: &impl serde::Serialize,
) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(value)
        .map_err(|e| raise("RaptrError", format!("not serialisable: {e}"), None))?;
    py.import("json")?.call_method1("loads", (text,))
}

#[pymethods]
impl Estimator {
    /// Loads `weights` (safetensors or ONNX; None: the bundled demo model, trained on synthetic
    /// scenes only) with `calib` (None: MMVR's), on `kernels` (None: $RAPTR_KERNELS or the
    /// fastest this CPU runs) and a pool of `threads` workers (None: one per CPU).
    #[new]
    #[pyo3(signature = (weights=None, calib=None, *, kernels=None, threads=None, onnx_config=None))]
    fn new(
        py: Python<'_>,
        weights: Option<PathBuf>,
        calib: Option<PathBuf>,
        kernels: Option<String>,
        threads: Option<usize>,
        onnx_config: Option<PathBuf>,
    ) -> PyResult<Self> {
        let options = load_options(kernels, threads)?;
        let (inner, weights) = py
            .detach(|| {
                on_process_pool(|| -> raptr::Result<_> {
                    let (file, info) = match &weights {
                        Some(path) => {
                            let file = Model::read_weights_with(path, onnx_config.as_deref())?;
                            let info = WeightsInfo::of(path, &file)?;
                            (file, info)
                        }
                        None => (bundled::weights()?, WeightsInfo::bundled()),
                    };
                    let calibration = match &calib {
                        Some(path) => Calibration::load(path)?,
                        None => bundled::calibration()?,
                    };
                    let model = Model::from_weights_with(file, &options)?;
                    Ok((raptr::Estimator::new(model, calibration), info))
                })
            })
            .or_raise()?;
        Ok(Self {
            inner: Arc::new(inner),
            weights,
            pid: std::process::id(),
        })
    }

    /// A model of the config file `config` (e.g. `weights/presets/hiber.json`) with random
    /// weights drawn from `seed`: for benchmarks and tests, its poses mean nothing.
    #[staticmethod]
    #[pyo3(signature = (config, *, seed=0, calib=None, kernels=None, threads=None))]
    fn random(
        py: Python<'_>,
        config: PathBuf,
        seed: u64,
        calib: Option<PathBuf>,
        kernels: Option<String>,
        threads: Option<usize>,
    ) -> PyResult<Self> {
        let options = load_options(kernels, threads)?;
        let inner = py
            .detach(|| {
                on_process_pool(|| -> raptr::Result<_> {
                    let text =
                        std::fs::read_to_string(&config).map_err(|source| raptr::Error::Io {
                            path: config.clone(),
                            source,
                        })?;
                    let cfg = Config::from_json(&text)?;
                    let calibration = match &calib {
                        Some(path) => Calibration::load(path)?,
                        None => bundled::calibration()?,
                    };
                    let model = Model::random(cfg, seed, &options)?;
                    Ok(raptr::Estimator::new(model, calibration))
                })
            })
            .or_raise()?;
        Ok(Self {
            inner: Arc::new(inner),
            weights: WeightsInfo {
                path: format!("<random weights, seed {seed}>"),
                sha256: String::new(),
                dtypes: vec!["f32".into()],
            },
            pid: std::process::id(),
        })
    }

    /// Poses of every sample of `hor` `[T, D, W]` or `[B, T, D, W]` and `ver` (`[.., D, H]`):
    /// one `SampleResult` per sample, its poses above `threshold` (highest score first) or its
    /// error. Raises only for the whole call (shapes, dtypes, options).
    #[pyo3(signature = (hor, ver, *, threshold=0.5, max_people=None, max_non_finite=0.5, initial_poses=false))]
    #[allow(clippy::too_many_arguments)]
    fn infer(
        &self,
        py: Python<'_>,
        hor: &Bound<'_, PyAny>,
        ver: &Bound<'_, PyAny>,
        threshold: f32,
        max_people: Option<usize>,
        max_non_finite: f64,
        initial_poses: bool,
    ) -> PyResult<Vec<SampleResult>> {
        let options = infer_options(threshold, max_people, max_non_finite, initial_poses)?;
        let outcomes = self.run(py, hor, ver, &options)?.0;
        outcomes
            .into_iter()
            .map(|o| SampleResult::new(py, o, None))
            .collect()
    }

    /// Like `infer`, as stacked arrays for vectorised metrics: `scores` `[B, N]`, `joints`
    /// `[B, N, K, 3]` (world metres), `valid` `[B, N]`; N is `max_people` or the model's
    /// queries, poses highest score first, rows past a sample's poses NaN and not valid.
    #[pyo3(signature = (hor, ver, *, threshold=0.5, max_people=None, max_non_finite=0.5))]
    fn infer_arrays(
        &self,
        py: Python<'_>,
        hor: &Bound<'_, PyAny>,
        ver: &Bound<'_, PyAny>,
        threshold: f32,
        max_people: Option<usize>,
        max_non_finite: f64,
    ) -> PyResult<BatchResult> {
        let options = infer_options(threshold, max_people, max_non_finite, false)?;
        let outcomes = self.run(py, hor, ver, &options)?.0;
        let cfg = self.inner.model().config();
        let n = max_people.unwrap_or(cfg.num_queries).min(cfg.num_queries);
        BatchResult::new(py, &outcomes, n, cfg.num_joints)
    }

    /// `infer`, also returning the seconds the library's own inference took (for the
    /// benchmark of the binding's overhead).
    #[pyo3(signature = (hor, ver, *, threshold=0.5))]
    fn _timed_infer(
        &self,
        py: Python<'_>,
        hor: &Bound<'_, PyAny>,
        ver: &Bound<'_, PyAny>,
        threshold: f32,
    ) -> PyResult<(Vec<SampleResult>, f64)> {
        let options = infer_options(threshold, None, 0.5, false)?;
        let (outcomes, seconds) = self.run(py, hor, ver, &options)?;
        let results = outcomes
            .into_iter()
            .map(|o| SampleResult::new(py, o, None))
            .collect::<PyResult<_>>()?;
        Ok((results, seconds))
    }

    /// The model's config, as a dict.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, self.inner.model().config())
    }

    /// The calibration, as a dict.
    #[getter]
    fn calibration<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, self.inner.calibration())
    }

    /// What reports say of the weights (path, SHA-256, dtypes), as a dict.
    #[getter]
    fn weights<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.weights)
    }

    /// The kernel path the model runs (`avx512`, `avx2`, `neon`, `portable`).
    #[getter]
    fn kernels(&self) -> String {
        self.inner.model().kernels().to_string()
    }

    /// Worker threads of the estimator's pool.
    #[getter]
    fn threads(&self) -> usize {
        self.inner.model().threads()
    }

    /// The model's joint names, in the order of a pose's rows.
    #[getter]
    fn joint_names(&self) -> Vec<String> {
        self.inner.model().config().joint_names.clone()
    }

    fn __repr__(&self) -> String {
        format!(
            "Estimator(weights={:?}, kernels={:?}, threads={})",
            self.weights.path,
            self.kernels(),
            self.threads()
        )
    }
}

impl Estimator {
    /// The library's inference of the caller's arrays, with the GIL released; also the seconds
    /// it took.
    fn run(
        &self,
        py: Python<'_>,
        hor: &Bound<'_, PyAny>,
        ver: &Bound<'_, PyAny>,
        options: &InferOptions,
    ) -> PyResult<(Vec<raptr::SampleOutcome>, f64)> {
        let estimator = self.get()?;
        let hor = Maps::from_py(hor, "horizontal")?;
        let ver = Maps::from_py(ver, "vertical")?;
        let (hor, ver) = (hor.view4(), ver.view4());
        py.detach(|| {
            let start = Instant::now();
            let outcomes = estimator.infer(hor, ver, options)?;
            Ok((outcomes, start.elapsed().as_secs_f64()))
        })
        .or_raise()
    }
}

/// The address of the first value of the float32 array the library reads for `maps` (for the
/// test that the caller's buffer is read in place).
#[pyfunction]
pub fn _input_address(maps: &Bound<'_, PyAny>) -> PyResult<usize> {
    let maps = Maps::from_py(maps, "given")?;
    Ok(maps.view4().as_ptr() as usize)
}

/// Why a sample has no poses: `kind` for programs (`non_finite_input`, `bad_frame`,
/// `non_finite_output`, `unreadable`), `message` for people.
#[pyclass(frozen, module = "raptr._raptr", get_all)]
pub struct SampleError {
    /// What kind of failure.
    pub kind: String,
    /// What is wrong: names the view, the frame or the file.
    pub message: String,
}

#[pymethods]
impl SampleError {
    fn __repr__(&self) -> String {
        format!(
            "SampleError(kind={:?}, message={:?})",
            self.kind, self.message
        )
    }
}

impl From<&raptr::SampleError> for SampleError {
    fn from(e: &raptr::SampleError) -> Self {
        let kind = serde_json::to_value(e.kind)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default();
        Self {
            kind,
            message: e.message.clone(),
        }
    }
}

/// One person: its score, its track in a stream, and its joints (rows in the order of
/// `Estimator.joint_names`).
#[pyclass(frozen, module = "raptr._raptr", get_all)]
pub struct Pose {
    /// The person's score, σ(logit).
    pub score: f32,
    /// The decoder query that found it.
    pub query: usize,
    /// Its id across the windows of a `PoseStream` (None outside a stream).
    pub track: Option<u64>,
    /// `[K, 3]` float32: world coordinates, metres.
    pub joints: Py<PyArray2<f32>>,
    /// `[K, 3]` float32: metric radar coordinates (lateral x, lateral y, depth), metres.
    pub radar: Py<PyArray2<f32>>,
    /// `[K, 3]` float32: the model's normalised coordinates, each in [0, 1] (what the PyTorch
    /// reference outputs).
    pub normalized: Py<PyArray2<f32>>,
    /// `[K, 2]` float32: camera pixels (NaN for a joint with none); None without a camera.
    pub pixel: Option<Py<PyArray2<f32>>>,
    /// `[K, 3]` float32: the pose decoder's world joints (with `initial_poses=True`).
    pub initial_joints: Option<Py<PyArray2<f32>>>,
}

#[pymethods]
impl Pose {
    fn __repr__(&self) -> String {
        format!(
            "Pose(score={}, query={}, track={:?})",
            self.score, self.query, self.track
        )
    }
}

/// `[K, 3]` of one coordinate of each joint.
fn rows(joints: &[raptr::Joint], of: impl Fn(&raptr::Joint) -> [f64; 3]) -> Array2<f32> {
    Array2::from_shape_fn((joints.len(), 3), |(k, c)| of(&joints[k])[c] as f32)
}

impl Pose {
    fn new(py: Python<'_>, pose: &raptr::Pose) -> Self {
        let pixel = pose.joints.iter().any(|j| j.pixel.is_some()).then(|| {
            let uv = Array2::from_shape_fn((pose.joints.len(), 2), |(k, c)| {
                pose.joints[k].pixel.map_or(f32::NAN, |p| p[c] as f32)
            });
            uv.into_pyarray(py).unbind()
        });
        Self {
            score: pose.score,
            query: pose.query,
            track: pose.track,
            joints: rows(&pose.joints, |j| j.world).into_pyarray(py).unbind(),
            radar: rows(&pose.joints, |j| j.radar).into_pyarray(py).unbind(),
            normalized: rows(&pose.joints, |j| j.normalized)
                .into_pyarray(py)
                .unbind(),
            pixel,
            initial_joints: pose
                .initial_joints
                .as_ref()
                .map(|i| rows(i, |j| j.world).into_pyarray(py).unbind()),
        }
    }
}

/// One sample's (or stream window's) result: its poses, or why it has none.
#[pyclass(frozen, module = "raptr._raptr", get_all)]
pub struct SampleResult {
    /// The poses above the threshold, highest score first (empty when `error` is set).
    pub poses: Vec<Py<Pose>>,
    /// Why the sample has no poses, or None.
    pub error: Option<Py<SampleError>>,
    /// The frame a stream window ends at (None outside a stream).
    pub frame_id: Option<u64>,
}

#[pymethods]
impl SampleResult {
    /// Whether the sample gave poses (perhaps none) rather than an error.
    #[getter]
    fn ok(&self) -> bool {
        self.error.is_none()
    }

    fn __repr__(&self) -> String {
        match &self.error {
            Some(e) => format!("SampleResult(error={})", e.get().__repr__()),
            None => {
                let poses: Vec<String> = self.poses.iter().map(|p| p.get().__repr__()).collect();
                format!("SampleResult(poses=[{}])", poses.join(", "))
            }
        }
    }
}

impl SampleResult {
    /// The result of one library outcome.
    pub(crate) fn new(
        py: Python<'_>,
        outcome: raptr::SampleOutcome,
        frame_id: Option<u64>,
    ) -> PyResult<Self> {
        Ok(match outcome {
            Ok(poses) => Self {
                poses: poses
                    .iter()
                    .map(|p| Py::new(py, Pose::new(py, p)))
                    .collect::<PyResult<_>>()?,
                error: None,
                frame_id,
            },
            Err(e) => Self {
                poses: Vec::new(),
                error: Some(Py::new(py, SampleError::from(&e))?),
                frame_id,
            },
        })
    }
}

/// A batch's poses as stacked arrays (`Estimator.infer_arrays`).
#[pyclass(frozen, module = "raptr._raptr", get_all)]
pub struct BatchResult {
    /// `[B, N]` float32: scores, highest first; NaN past a sample's poses.
    pub scores: Py<PyArray2<f32>>,
    /// `[B, N, K, 3]` float32: world joints, metres; NaN past a sample's poses.
    pub joints: Py<PyArray4<f32>>,
    /// `[B, N]` bool: the pose is there.
    pub valid: Py<numpy::PyArray2<bool>>,
    /// Per sample, why it has no poses, or None.
    pub errors: Vec<Option<Py<SampleError>>>,
}

impl BatchResult {
    fn new(
        py: Python<'_>,
        outcomes: &[raptr::SampleOutcome],
        n: usize,
        k: usize,
    ) -> PyResult<Self> {
        let b = outcomes.len();
        let mut scores = Array2::from_elem((b, n), f32::NAN);
        let mut joints = Array4::from_elem((b, n, k, 3), f32::NAN);
        let mut valid = Array2::from_elem((b, n), false);
        let mut errors = Vec::with_capacity(b);
        for (i, outcome) in outcomes.iter().enumerate() {
            match outcome {
                Ok(poses) => {
                    for (j, pose) in poses.iter().take(n).enumerate() {
                        scores[[i, j]] = pose.score;
                        valid[[i, j]] = true;
                        for (kk, joint) in pose.joints.iter().enumerate() {
                            for c in 0..3 {
                                joints[[i, j, kk, c]] = joint.world[c] as f32;
                            }
                        }
                    }
                    errors.push(None);
                }
                Err(e) => errors.push(Some(Py::new(py, SampleError::from(e))?)),
            }
        }
        Ok(Self {
            scores: scores.into_pyarray(py).unbind(),
            joints: joints.into_pyarray(py).unbind(),
            valid: valid.into_pyarray(py).unbind(),
            errors,
        })
    }
}
