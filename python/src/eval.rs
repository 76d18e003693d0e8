//! Evaluation: `raptr.open_dataset`, `raptr.evaluate`, `raptr.EvalReport` and
//! `raptr.synthesize`, on the library's `raptr::eval` and `raptr::dataset`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use numpy::ndarray::{Array2, Array3, Axis};
use numpy::{IntoPyArray, PyArray2, PyArray3};
use pyo3::prelude::*;

use raptr::dataset::{write_synthetic, SynthOptions};
use raptr::eval::{
    evaluate as run_evaluation, EvalDataset, EvalOptions, EvalReport as Report, PredictionSink,
    Predictor, SavedPredictions, Shard,
};
use raptr::{Calibration, Config};

use crate::errors::{raise, to_py, OrRaise};
use crate::estimator::{infer_options, to_python, Estimator};
use crate::files::config_of;

/// A dataset opened for evaluation (raptr's, MMVR's or HIBER's layout): a sequence of labelled
/// samples, read as they are indexed.
#[pyclass(frozen, module = "raptr._raptr")]
pub struct Dataset {
    inner: Arc<EvalDataset>,
    /// The model config samples are read with (their shapes, MMVR's and HIBER's labels).
    config: Config,
    calibration: Calibration,
}

/// One labelled sample of a `Dataset`.
#[pyclass(frozen, module = "raptr._raptr", get_all)]
pub struct Sample {
    /// The sample's name (its file).
    pub name: String,
    /// Its recording day, where the layout has days.
    pub day: Option<u32>,
    /// `[T, D, W]` float32: the raw horizontal heatmaps.
    pub hor: Py<PyArray3<f32>>,
    /// `[T, D, H]` float32: the raw vertical heatmaps.
    pub ver: Py<PyArray3<f32>>,
    /// `[P, K, 3]` float64: each person's joints in metric radar coordinates (P = 0 where the
    /// layout labels boxes only).
    pub joints: Py<PyArray3<f64>>,
    /// `[P, 6]` float64: each person's 3D box (centre, then edge lengths), where labelled.
    pub boxes: Py<PyArray2<f64>>,
}

/// Per person, its rows, as `[P, K, 3]`.
fn people(rows: &[Vec<[f64; 3]>], k: usize) -> Array3<f64> {
    Array3::from_shape_fn((rows.len(), k, 3), |(p, j, c)| {
        rows[p].get(j).map_or(f64::NAN, |r| r[c])
    })
}

#[pymethods]
impl Dataset {
    /// Number of samples.
    fn __len__(&self) -> usize {
        self.inner.samples().len()
    }

    /// Sample `index` (negative counts from the end), read now.
    fn __getitem__(&self, py: Python<'_>, index: isize) -> PyResult<Sample> {
        let n = self.inner.samples().len() as isize;
        let i = if index < 0 { index + n } else { index };
        if !(0..n).contains(&i) {
            return Err(pyo3::exceptions::PyIndexError::new_err(format!(
                "sample {index} of a dataset of {n}"
            )));
        }
        let sample = &self.inner.samples()[i as usize];
        let (maps, labels) = py
            .detach(|| {
                self.inner
                    .source()
                    .load(sample, &self.config, &self.calibration)
            })
            .or_raise()?;
        let k = self.config.num_joints;
        let boxes = Array2::from_shape_fn((labels.boxes.len(), 6), |(p, c)| {
            let b = &labels.boxes[p];
            if c < 3 {
                b.centre[c]
            } else {
                b.size[c - 3]
            }
        });
        Ok(Sample {
            name: sample.name.clone(),
            day: sample.day,
            hor: maps
                .hor
                .index_axis_move(Axis(0), 0)
                .into_pyarray(py)
                .unbind(),
            ver: maps
                .ver
                .index_axis_move(Axis(0), 0)
                .into_pyarray(py)
                .unbind(),
            joints: people(&labels.joints, k).into_pyarray(py).unbind(),
            boxes: boxes.into_pyarray(py).unbind(),
        })
    }

    /// Every sample's name, in the order shards slice.
    #[getter]
    fn names(&self) -> Vec<String> {
        self.inner
            .samples()
            .iter()
            .map(|s| s.name.clone())
            .collect()
    }

    /// The names of the samples of `shard` (`"i/n"` or `(i, n)`: every n-th sample from the
    /// i-th), in order: the library's one definition of a shard, for drivers that plan them.
    fn shard_names(&self, shard: &Bound<'_, PyAny>) -> PyResult<Vec<String>> {
        let shard = shard_of(Some(shard))?;
        Ok(self
            .inner
            .shard(shard)
            .into_iter()
            .map(|s| s.name)
            .collect())
    }

    /// `raptr`, `mmvr` or `hiber`.
    #[getter]
    fn layout(&self) -> &'static str {
        self.inner.source().layout()
    }

    /// The dataset folder.
    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.dir().to_path_buf()
    }

    /// What identifies the dataset wherever it lies (layout, samples, digests), as a dict.
    #[getter]
    fn identity<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.inner.identity())
    }

    fn __repr__(&self) -> String {
        format!(
            "Dataset(path={:?}, layout={:?}, samples={})",
            self.inner.dir(),
            self.layout(),
            self.__len__()
        )
    }
}

/// Opens a dataset folder for evaluation: raptr's layout (`dataset.json`, from
/// `raptr.synthesize` or `raptr-infer synth`), MMVR's or HIBER's, keeping what `split` (a
/// file of sample names) lists. Samples are read with `estimator`'s config (None: the bundled
/// model's).
#[pyfunction]
#[pyo3(signature = (path, split=None, *, estimator=None))]
pub fn open_dataset(
    py: Python<'_>,
    path: PathBuf,
    split: Option<PathBuf>,
    estimator: Option<PyRef<'_, Estimator>>,
) -> PyResult<Dataset> {
    let config = config_of(estimator.as_deref())?;
    let inner = py
        .detach(|| EvalDataset::open(&path, split.as_deref()))
        .or_raise()?;
    let calibration = inner.calibration().or_raise()?;
    Ok(Dataset {
        inner: Arc::new(inner),
        config,
        calibration,
    })
}

/// Writes `count` labelled synthetic scenes (seeded) into `path` in raptr's layout, for the
/// shapes and joints of `estimator`'s model (None: the bundled one) and `calib` (None: MMVR's).
#[pyfunction]
#[pyo3(signature = (path, count=64, *, seed=0, max_people=3, estimator=None, calib=None))]
pub fn synthesize(
    py: Python<'_>,
    path: PathBuf,
    count: usize,
    seed: u64,
    max_people: usize,
    estimator: Option<PyRef<'_, Estimator>>,
    calib: Option<PathBuf>,
) -> PyResult<()> {
    let config = config_of(estimator.as_deref())?;
    let options = SynthOptions {
        count,
        seed,
        max_people,
    };
    py.detach(|| {
        let calibration = match &calib {
            Some(p) => Calibration::load(p)?,
            None => raptr::bundled::calibration()?,
        };
        write_synthetic(&path, &options, &config, &calibration)
    })
    .or_raise()
}

/// A shard from Python: None (the whole dataset), `"i/n"` or `(i, n)`.
fn shard_of(shard: Option<&Bound<'_, PyAny>>) -> PyResult<Shard> {
    let Some(shard) = shard else {
        return Ok(Shard::WHOLE);
    };
    if let Ok(text) = shard.extract::<String>() {
        return text.parse::<Shard>().or_raise();
    }
    let (i, n) = shard.extract::<(usize, usize)>().map_err(|_| {
        raise(
            "OptionsError",
            "shard must be None, \"i/n\" or (i, n)".into(),
            None,
        )
    })?;
    Shard::new(i, n).or_raise()
}

/// A file written whole or not at all: under a temporary name beside it, renamed when done.
struct Staged {
    path: PathBuf,
    partial: PathBuf,
    out: BufWriter<File>,
}

impl Staged {
    fn create(path: &Path) -> raptr::Result<Self> {
        let name = path
            .file_name()
            .map_or_else(Default::default, |n| n.to_os_string());
        let mut partial_name = std::ffi::OsString::from(".");
        partial_name.push(&name);
        partial_name.push(format!(".partial-{}", std::process::id()));
        let partial = path.with_file_name(partial_name);
        let io = |source| raptr::Error::Io {
            path: partial.clone(),
            source,
        };
        let out = BufWriter::new(File::create(&partial).map_err(io)?);
        Ok(Self {
            path: path.to_path_buf(),
            partial,
            out,
        })
    }

    fn commit(self) -> raptr::Result<()> {
        let io = |source| raptr::Error::Io {
            path: self.path.clone(),
            source,
        };
        let file = self.out.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        std::fs::rename(&self.partial, &self.path).map_err(io)
    }
}

/// Evaluates `predictor` (an `Estimator`, or the path of predictions saved earlier) on
/// `dataset` or its `shard`, batch by batch with the GIL released; returns the shard's
/// mergeable `EvalReport`. `progress(done, total)` is called after each batch; Ctrl-C stops
/// the run at the next batch.
#[pyfunction]
#[pyo3(signature = (
    dataset, predictor, *, shard=None, batch_size=8, skip_bad=false, save_predictions=None,
    threshold=0.5, max_people=None, max_non_finite=0.5, calib=None, progress=None
))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    py: Python<'_>,
    dataset: &Dataset,
    predictor: &Bound<'_, PyAny>,
    shard: Option<&Bound<'_, PyAny>>,
    batch_size: usize,
    skip_bad: bool,
    save_predictions: Option<PathBuf>,
    threshold: f32,
    max_people: Option<usize>,
    max_non_finite: f64,
    calib: Option<PathBuf>,
    progress: Option<Py<PyAny>>,
) -> PyResult<EvalReport> {
    let options = infer_options(threshold, max_people, max_non_finite, false)?;
    let eval_options = EvalOptions {
        shard: shard_of(shard)?,
        batch_size,
        skip_bad,
        calibration: calib.map(Calibration::load).transpose().or_raise()?,
        preprocess: None,
    };
    eval_options.validate().or_raise()?;
    let model = predictor.extract::<PyRef<'_, Estimator>>().ok();
    let saved_path = match &model {
        Some(_) => None,
        None => Some(predictor.extract::<PathBuf>().map_err(|_| {
            raise(
                "OptionsError",
                "predictor must be an Estimator or the path of saved predictions".into(),
                None,
            )
        })?),
    };
    let estimator = model.as_ref().map(|m| m.get()).transpose()?.cloned();
    let weights = model.as_ref().map(|m| m.weights.clone());
    let data = Arc::clone(&dataset.inner);
    let mut stopped: Option<PyErr> = None;
    let result = py.detach(|| -> raptr::Result<Report> {
        let predictor = match (&estimator, weights, &saved_path) {
            (Some(estimator), Some(weights), _) => Predictor::Model {
                estimator,
                options: &options,
                weights,
            },
            (_, _, Some(path)) => Predictor::Saved(Box::new(SavedPredictions::read(path, &data)?)),
            _ => unreachable!("a predictor is a model or a saved file"),
        };
        let mut on_batch = |p: raptr::eval::Progress| {
            Python::attach(|py| {
                let call = py.check_signals().and_then(|()| match &progress {
                    Some(f) => f.call1(py, (p.done, p.total)).map(drop),
                    None => Ok(()),
                });
                match call {
                    Ok(()) => ControlFlow::Continue(()),
                    Err(e) => {
                        stopped = Some(e);
                        ControlFlow::Break(())
                    }
                }
            })
        };
        match &save_predictions {
            Some(path) => {
                let mut staged = Staged::create(path)?;
                let sink = PredictionSink {
                    out: &mut staged.out as &mut dyn Write,
                    name: path.clone(),
                };
                let report = run_evaluation(
                    &data,
                    &predictor,
                    &eval_options,
                    Some(sink),
                    Some(&mut on_batch),
                );
                match report {
                    Ok(report) => {
                        staged.commit()?;
                        Ok(report)
                    }
                    Err(e) => {
                        let _ = std::fs::remove_file(&staged.partial);
                        Err(e)
                    }
                }
            }
            None => run_evaluation(&data, &predictor, &eval_options, None, Some(&mut on_batch)),
        }
    });
    match result {
        Ok(report) => Ok(EvalReport { inner: report }),
        Err(raptr::Error::Cancelled) if stopped.is_some() => Err(stopped.expect("checked")),
        Err(e) => Err(to_py(e)),
    }
}

/// The report of an evaluation (a shard, or merged shards): sums and counts, so that shard
/// reports merge exactly.
#[pyclass(frozen, module = "raptr._raptr")]
pub struct EvalReport {
    inner: Report,
}

#[pymethods]
impl EvalReport {
    /// The metrics table, as `raptr-infer eval` prints it (markdown).
    fn table(&self) -> PyResult<String> {
        self.inner.table().or_raise()
    }

    /// The report as JSON, as `raptr-infer eval -o` writes it.
    fn to_json(&self) -> String {
        serde_json::to_string_pretty(&self.inner).expect("a report serialises")
    }

    /// A report from its JSON (`to_json`, or a file of `raptr-infer eval -o`).
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        let inner = serde_json::from_str(text)
            .map_err(|e| raise("EvaluationError", format!("not an eval report: {e}"), None))?;
        Ok(Self { inner })
    }

    /// The metrics (sums and counts), as a dict.
    #[getter]
    fn metrics<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.inner.report)
    }

    /// The shards it covers (`"i/n"`).
    #[getter]
    fn shards(&self) -> Vec<String> {
        self.inner.shards.clone()
    }

    /// The samples that failed and were left out: `(sample, kind, message)`.
    #[getter]
    fn failed(&self) -> Vec<(String, String, String)> {
        self.inner
            .failed
            .iter()
            .map(|f| {
                let e = crate::estimator::SampleError::from(&f.error);
                (f.sample.clone(), e.kind, e.message)
            })
            .collect()
    }

    /// What identifies the dataset evaluated, as a dict.
    #[getter]
    fn identity<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.inner.identity)
    }

    /// Sums shard reports into the report of what they cover, with `raptr-infer eval-merge`'s
    /// checks: the same dataset, model and settings, no shard twice, every shard unless
    /// `partial`.
    #[staticmethod]
    #[pyo3(signature = (reports, partial=false))]
    fn merge(reports: Vec<PyRef<'_, EvalReport>>, partial: bool) -> PyResult<Self> {
        let parts = reports
            .iter()
            .enumerate()
            .map(|(i, r)| (format!("report {i}"), r.inner.clone()));
        let inner = Report::merge(parts, partial).or_raise()?;
        Ok(Self { inner })
    }

    fn __repr__(&self) -> String {
        format!(
            "EvalReport(dataset={:?}, shards={:?}, failed={})",
            self.inner.dataset,
            self.inner.shards,
            self.inner.failed.len()
        )
    }
}
