//! Evaluation of a model (or of saved predictions) over a dataset, for every driver alike:
//! the CLI's `eval`, a Python script, a distributed engine. The library defines the shards
//! ([`Shard`]: deterministic sample lists), runs the batches ([`evaluate`]) and returns an
//! [`EvalReport`] whose shards merge ([`EvalReport::merge`]) into exactly the report of the
//! whole, refusing reports of another dataset, model or setting. The metrics themselves are
//! [`metrics`].

pub mod metrics;
mod saved;

use std::fmt;
use std::io::Write;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use ndarray::{concatenate, Axis};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub use metrics::{oks, MatchedPerson, Mean, Metrics, Prediction, COCO17_SIGMAS};
pub use saved::{PredictionsHeader, SavedJoint, SavedOutcome, SavedPose, SavedPredictions};

use crate::config::ViewPreprocess;
use crate::coords::Calibration;
use crate::dataset::{Labels, SampleRef, Source};
use crate::digest::hex;
use crate::error::{Error, Result, SampleError, SampleErrorKind};
use crate::estimator::{Estimator, InferOptions, Pose};
use crate::input::Heatmaps;
use crate::model::Workspace;
use crate::report::{SampleEntry, WeightsInfo, SCHEMA_VERSION};

/// Shard `index` of `count`: the samples whose position in the dataset's sample list is
/// `index` modulo `count`. Every driver slices a dataset the same way, so shards evaluated
/// anywhere merge into the report of the whole.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shard {
    index: usize,
    count: usize,
}

impl Shard {
    /// The whole dataset: shard 0 of 1.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Shard `index` of `count`, checked.
    pub fn new(index: usize, count: usize) -> Result<Self> {
        if index >= count {
            return Err(Error::Options(format!(
                "shard {index}/{count}: expected I/N with 0 <= I < N"
            )));
        }
        Ok(Self { index, count })
    }

    /// Which shard, `0 <= index < count`.
    pub fn index(&self) -> usize {
        self.index
    }

    /// How many shards the dataset is cut into.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Whether the sample at `position` of the dataset's list belongs to this shard.
    pub fn contains(&self, position: usize) -> bool {
        position % self.count == self.index
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = Error;

    /// `"i/n"`.
    fn from_str(s: &str) -> Result<Self> {
        let bad = || Error::Options(format!("shard {s:?}: expected I/N with 0 <= I < N"));
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (i, n) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        Shard::new(i, n).map_err(|_| bad())
    }
}

/// A dataset opened for evaluation: its folder, its [`Source`] (raptr's layout, MMVR's or
/// HIBER's), the digest of the split file that selected part of it, and its sample list,
/// listed once when opened (MMVR has about 345,000 samples).
#[derive(Clone, Debug)]
pub struct EvalDataset {
    dir: PathBuf,
    source: Source,
    split_sha256: Option<String>,
    samples: Vec<SampleRef>,
}

impl EvalDataset {
    /// Opens `dir` ([`Source::open`]), keeping only what `split` names when given.
    pub fn open(dir: &Path, split: Option<&Path>) -> Result<Self> {
        let source = Source::open(dir, split)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            samples: source.samples(),
            source,
            split_sha256: split.map(crate::digest::file_sha256).transpose()?,
        })
    }

    /// The dataset folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The samples and how to read them.
    pub fn source(&self) -> &Source {
        &self.source
    }

    /// SHA-256 of the split file, when one kept part of the dataset.
    pub fn split_sha256(&self) -> Option<&str> {
        self.split_sha256.as_deref()
    }

    /// Every sample, in the fixed order shards slice.
    pub fn samples(&self) -> &[SampleRef] {
        &self.samples
    }

    /// The samples of `shard`, in order.
    pub fn shard(&self, shard: Shard) -> Vec<SampleRef> {
        self.samples
            .iter()
            .enumerate()
            .filter(|(i, _)| shard.contains(*i))
            .map(|(_, s)| s.clone())
            .collect()
    }

    /// What identifies the dataset wherever it lies.
    pub fn identity(&self) -> DatasetIdentity {
        let mut digest = Sha256::new();
        let samples = &self.samples;
        for s in samples {
            let name = Path::new(&s.name);
            let relative = name.strip_prefix(&self.dir).unwrap_or(name);
            digest.update(relative.to_string_lossy().as_bytes());
            digest.update(b"\n");
        }
        DatasetIdentity {
            layout: self.source.layout().into(),
            samples: samples.len(),
            sha256: hex(&digest.finalize()),
            content_sha256: self.source.content_sha256(),
        }
    }

    /// How saved predictions name a sample: in raptr's layout its number (`NNNNN`, from the
    /// file name, wherever the dataset lies); in MMVR's and HIBER's its path relative to the
    /// dataset folder (`P1/d5s2/000/00383_radar.npz`).
    pub fn sample_key(&self, name: &str) -> Option<String> {
        let path = Path::new(name);
        match self.source {
            Source::Raptr(_) => {
                let stem = path.file_stem()?.to_str()?;
                stem.parse::<usize>().ok().map(|i| format!("{i:05}"))
            }
            _ => Some(
                path.strip_prefix(&self.dir)
                    .unwrap_or(path)
                    .to_string_lossy()
                    .into_owned(),
            ),
        }
    }

    /// The layout's own calibration: the one raptr's layout records in `dataset.json`, the
    /// bundled HIBER or MMVR one for those layouts.
    pub fn calibration(&self) -> Result<Calibration> {
        match &self.source {
            Source::Raptr(d) => Ok(d.info.calibration.clone()),
            Source::Hiber(_) => crate::bundled::hiber_calibration(),
            Source::Mmvr(_) => crate::bundled::calibration(),
        }
    }
}

/// What identifies a dataset wherever it lies: its layout, sample count, a digest of its
/// sample names (relative to the dataset folder, in the evaluation's order) and, where the
/// dataset records its samples' digests (raptr's layout), a digest of its content.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetIdentity {
    /// `raptr`, `mmvr` or `hiber`.
    pub layout: String,
    /// Samples in the whole dataset (all shards).
    pub samples: usize,
    /// SHA-256 of the sample names, one a line.
    pub sha256: String,
    /// SHA-256 of the sample digests `dataset.json` records, one a line (raptr's layout; `None`
    /// for MMVR and HIBER, whose shards record the digest of what they read instead).
    #[serde(default)]
    pub content_sha256: Option<String>,
}

impl fmt::Display for DatasetIdentity {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(
            f,
            "{} samples of {} layout, names digest {}, content digest {}",
            self.samples,
            self.layout,
            self.sha256.chars().take(12).collect::<String>(),
            self.content_sha256.as_deref().unwrap_or("none")
        )
    }
}

/// The settings of an evaluation that change its numbers: shards merge only when they are
/// the same. The kernel path and the batch size are left out (they change results by rounding
/// alone, within 1e-5); the inference options are those of the model's run (absent when saved
/// predictions are scored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSettings {
    /// [`InferOptions::threshold`].
    pub threshold: Option<f32>,
    /// [`InferOptions::max_people`].
    pub max_people: Option<usize>,
    /// [`InferOptions::max_non_finite`].
    pub max_non_finite: Option<f64>,
    /// The calibration the labels and poses were placed with.
    pub calibration: Calibration,
    /// The preprocessing that replaced the model's (per recording day) preprocessing.
    pub preprocess: Option<ViewPreprocess>,
    /// SHA-256 of the split file, when one kept part of the dataset.
    pub split_sha256: Option<String>,
}

impl EvalSettings {
    /// The first setting in which `other` differs, named with both values.
    fn difference(&self, other: &Self) -> Option<String> {
        let show = |v: &dyn fmt::Debug| format!("{v:?}");
        let fields = [
            ("threshold", show(&self.threshold), show(&other.threshold)),
            (
                "max_people",
                show(&self.max_people),
                show(&other.max_people),
            ),
            (
                "max_non_finite",
                show(&self.max_non_finite),
                show(&other.max_non_finite),
            ),
            (
                "the calibration",
                show(&self.calibration),
                show(&other.calibration),
            ),
            (
                "the preprocessing",
                show(&self.preprocess),
                show(&other.preprocess),
            ),
            (
                "the split file (SHA-256)",
                show(&self.split_sha256),
                show(&other.split_sha256),
            ),
        ];
        fields
            .into_iter()
            .find(|(_, a, b)| a != b)
            .map(|(name, a, b)| format!("{name} differs: {b} here, {a} in the first report"))
    }
}

/// A dataset sample left out of the metrics, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailedSample {
    /// The sample's name in the dataset.
    pub sample: String,
    /// Its error, as in inference reports.
    pub error: SampleError,
}

/// The report of an evaluation (or of one shard of it): what was evaluated, with what, and the
/// metrics as sums and counts. What `eval -o` writes and `eval-merge` reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// [`SCHEMA_VERSION`] of the writer (absent before versions were recorded).
    #[serde(default)]
    pub schema_version: u32,
    /// The dataset folder.
    pub dataset: String,
    /// Which dataset: shards merge only with shards of the same one.
    pub identity: DatasetIdentity,
    /// The model, when one ran (absent with saved predictions).
    pub weights: Option<WeightsInfo>,
    /// The predictions file, when saved predictions were scored.
    pub predictions: Option<String>,
    /// Everything besides the weights and the dataset that changes the numbers.
    pub settings: EvalSettings,
    /// The shards covered (`"i/n"`), `["0/1"]` for a whole run.
    pub shards: Vec<String>,
    /// Per entry of `shards`, the SHA-256 of what that shard read: each sample's key and the
    /// SHA-256 of its files, one a line.
    pub content_sha256: Vec<String>,
    /// Samples that failed and were left out (with `skip_bad`).
    pub failed: Vec<FailedSample>,
    /// The metrics, as sums and counts.
    pub report: Metrics,
}

impl EvalReport {
    /// How many shards the report covers, and of how many; an error for mixed shard counts.
    pub fn coverage(&self) -> Result<(usize, usize)> {
        let mut of = None;
        for shard in &self.shards {
            let n = shard.parse::<Shard>()?.count();
            match of {
                Some(m) if m != n => {
                    return Err(Error::Evaluation(format!(
                        "shards of {m} and of {n} parts cannot be merged (a whole report is \
                         shard 0/1)"
                    )))
                }
                _ => of = Some(n),
            }
        }
        Ok((self.shards.len(), of.unwrap_or(1)))
    }

    /// Sums shard reports, each named for messages (its file), into the report of what they
    /// cover. Refuses a report of another dataset, model, predictions file or setting, a shard
    /// given twice, and (unless `partial`) an incomplete set of shards.
    pub fn merge(
        parts: impl IntoIterator<Item = (String, EvalReport)>,
        partial: bool,
    ) -> Result<EvalReport> {
        let mut merged: Option<EvalReport> = None;
        for (name, part) in parts {
            let fail = |m: String| Error::Evaluation(format!("{name}: {m}"));
            if part.schema_version > SCHEMA_VERSION {
                return Err(fail(format!(
                    "written by a newer raptr (report schema version {}; this one reads up to \
                     {SCHEMA_VERSION})",
                    part.schema_version
                )));
            }
            let Some(m) = &mut merged else {
                part.coverage().map_err(|e| fail(e.to_string()))?;
                merged = Some(part);
                continue;
            };
            if m.identity != part.identity {
                return Err(fail(format!(
                    "another dataset ({}; the first report has {})",
                    part.identity, m.identity
                )));
            }
            if m.weights != part.weights || m.predictions != part.predictions {
                return Err(fail("another model or predictions".into()));
            }
            if let Some(difference) = m.settings.difference(&part.settings) {
                return Err(fail(format!("run with other settings: {difference}")));
            }
            if let Some(dup) = part.shards.iter().find(|s| m.shards.contains(s)) {
                return Err(fail(format!("shard {dup} is already merged")));
            }
            m.report.merge(&part.report).map_err(fail)?;
            m.shards.extend(part.shards);
            m.content_sha256.extend(part.content_sha256);
            m.failed.extend(part.failed);
            m.coverage().map_err(|e| fail(e.to_string()))?;
        }
        let mut merged = merged.ok_or_else(|| Error::Evaluation("no reports to merge".into()))?;
        merged.schema_version = SCHEMA_VERSION;
        let (covered, of) = merged.coverage()?;
        if covered < of && !partial {
            return Err(Error::Evaluation(format!(
                "{covered} of {of} shards given ({}): an incomplete set merges only as partial",
                merged.shards.join(", ")
            )));
        }
        Ok(merged)
    }

    /// The metrics table (markdown, the paper's Table 1 in cm, then per joint), with a line
    /// for a partial set of shards and the count of failed samples.
    pub fn table(&self) -> Result<String> {
        let (covered, of) = self.coverage()?;
        let mut s = String::new();
        if covered < of {
            s += &format!("**partial: {covered} of {of} shards**\n\n");
        }
        s += &self.report.markdown();
        if !self.failed.is_empty() {
            let n = self.failed.len();
            s += &format!(
                "\n{n} {} failed and were left out (listed with their errors in the JSON \
                 report)\n",
                if n == 1 { "sample" } else { "samples" }
            );
        }
        Ok(s)
    }
}

/// What makes the predictions: a model, or predictions saved earlier.
pub enum Predictor<'a> {
    /// A model run here on every sample.
    Model {
        /// The model and its calibration (replaced by the evaluation's).
        estimator: &'a Estimator,
        /// Its inference options.
        options: &'a InferOptions,
        /// What the report says of the weights.
        weights: WeightsInfo,
    },
    /// Predictions read from a file ([`SavedPredictions::read`]).
    Saved(Box<SavedPredictions>),
}

/// Where saved predictions go ([`evaluate`]'s `save_predictions`): a writer and the name
/// errors give it.
pub struct PredictionSink<'a> {
    /// The writer: the header line, then one line a sample.
    pub out: &'a mut dyn Write,
    /// What errors call it (a file, or `standard output`).
    pub name: PathBuf,
}

/// How far an evaluation is, for a progress callback.
#[derive(Debug)]
pub struct Progress<'a> {
    /// Samples done (evaluated, skipped or failed).
    pub done: usize,
    /// Samples of the shard.
    pub total: usize,
    /// The samples of the last batch that failed and were left out (with `skip_bad`).
    pub failed: &'a [FailedSample],
}

/// How an evaluation runs: the settings a driver passes to every shard.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Which shard of the dataset.
    pub shard: Shard,
    /// Samples per batch (at least 1); a batch's samples of one recording day share a forward
    /// pass.
    pub batch_size: usize,
    /// A failed sample is listed in [`EvalReport::failed`] and left out, rather than stopping
    /// the run with [`Error::Sample`].
    pub skip_bad: bool,
    /// The calibration of labels and poses (default: [`EvalDataset::calibration`]).
    pub calibration: Option<Calibration>,
    /// Preprocessing that replaces the model's (per recording day) preprocessing.
    pub preprocess: Option<ViewPreprocess>,
}

impl EvalOptions {
    /// Checks the options' ranges (the batch size, [`crate::input::check_batch_size`]); a
    /// driver may call it before reading anything, [`evaluate`] does.
    pub fn validate(&self) -> Result<()> {
        Shard::new(self.shard.index, self.shard.count)?;
        crate::input::check_batch_size(self.batch_size)
    }
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            shard: Shard::WHOLE,
            batch_size: 8,
            skip_bad: false,
            calibration: None,
            preprocess: None,
        }
    }
}

/// Called after each batch of [`evaluate`]; [`ControlFlow::Break`] stops the run with
/// [`Error::Cancelled`].
pub type ProgressCallback<'a> = &'a mut dyn FnMut(Progress) -> ControlFlow<()>;

/// A sample that could not be read.
fn unreadable(e: Error) -> SampleError {
    SampleError::new(SampleErrorKind::Unreadable, e.to_string())
}

/// One evaluation's running state.
struct Run<'a, 's> {
    dataset: &'a EvalDataset,
    calibration: &'a Calibration,
    skip_bad: bool,
    metrics: Metrics,
    failed: Vec<FailedSample>,
    /// The digest of what this shard read: each sample's key and SHA-256, one a line.
    content: Sha256,
    sink: Option<PredictionSink<'s>>,
    /// The model's scratch memory, kept from one batch to the next.
    workspace: Workspace,
}

impl Run<'_, '_> {
    /// A failed sample: left out with `skip_bad`, else the run's error.
    fn fail(&mut self, name: &str, error: SampleError) -> Result<()> {
        if !self.skip_bad {
            return Err(Error::Sample {
                sample: name.into(),
                error,
            });
        }
        self.failed.push(FailedSample {
            sample: name.into(),
            error,
        });
        Ok(())
    }

    /// Records that sample `name` read files of digest `sha256`.
    fn read(&mut self, name: &str, sha256: &str) {
        let key = self.dataset.sample_key(name).unwrap_or_default();
        self.content.update(format!("{key}\t{sha256}\n"));
    }

    /// Saves a sample's outcome when predictions are saved.
    fn save(
        &mut self,
        name: &str,
        sha256: Option<&str>,
        outcome: std::result::Result<&[Pose], &SampleError>,
    ) -> Result<()> {
        let Some(sink) = self.sink.as_mut() else {
            return Ok(());
        };
        let key = self.dataset.sample_key(name);
        let entry = SampleEntry {
            sha256: sha256.map(str::to_string),
            ..SampleEntry::new(key.as_deref().unwrap_or(name), 0, outcome)
        };
        let io = |source| Error::Io {
            path: sink.name.clone(),
            source,
        };
        serde_json::to_writer(&mut *sink.out, &entry).map_err(|e| io(e.into()))?;
        writeln!(sink.out).map_err(io)
    }

    /// Scores a sample's predictions against its labels.
    fn score(&mut self, predictions: &[Prediction], labels: &Labels) {
        self.metrics.add_frame(predictions, labels);
        self.metrics.add_calibration_check(labels, self.calibration);
    }
}

/// Evaluates `predictor` on the shard of `dataset` that `options` names: reads each sample,
/// runs the model batch by batch (or looks up the saved predictions), scores them against the
/// labels, and returns the shard's report. Saved predictions must be of this dataset: a header
/// that names another, or a sample predicted from an input of another digest, is refused.
/// With `save_predictions` (a model predictor only), every sample's poses or error are written
/// there too; `progress`, when given, is called after each batch and may cancel the run.
pub fn evaluate(
    dataset: &EvalDataset,
    predictor: &Predictor,
    options: &EvalOptions,
    save_predictions: Option<PredictionSink>,
    mut progress: Option<ProgressCallback>,
) -> Result<EvalReport> {
    options.validate()?;
    let source = dataset.source();
    let identity = dataset.identity();
    let calibration = match &options.calibration {
        Some(c) => c.clone(),
        None => dataset.calibration()?,
    };
    // MMVR's and HIBER's labels are read with the config of the model that made the
    // predictions.
    let config = match predictor {
        Predictor::Model { estimator, .. } => Some(estimator.model().config().clone()),
        Predictor::Saved(saved) => saved.config.clone(),
    };
    if config.is_none() && !matches!(source, Source::Raptr(_)) {
        return Err(Error::Evaluation(format!(
            "saved predictions: their header has no model config, which reading {} labels \
             needs (save them again with this raptr)",
            source.layout()
        )));
    }
    let joint_names = match (&config, source.joint_names()) {
        (Some(cfg), names) if matches!(predictor, Predictor::Model { .. }) => {
            let want = match (source, names) {
                (_, Some(names)) if names != cfg.joint_names => {
                    Some(format!("the dataset's joints {names:?}"))
                }
                (Source::Mmvr(_), _) if cfg.num_joints != 17 => {
                    Some("MMVR's 17 COCO keypoints".into())
                }
                (Source::Hiber(_), _) if cfg.num_joints != 14 => Some("HIBER's 14 joints".into()),
                _ => None,
            };
            if let Some(want) = want {
                return Err(Error::Evaluation(format!(
                    "the model's {} joints do not match {want}",
                    cfg.num_joints
                )));
            }
            cfg.joint_names.clone()
        }
        (_, Some(names)) => names,
        (Some(cfg), None) => cfg.joint_names.clone(),
        (None, None) => unreachable!("a config unless raptr's layout, which names its joints"),
    };
    if let Predictor::Saved(saved) = predictor {
        if let Some(named) = saved.dataset.as_ref().filter(|d| **d != identity) {
            return Err(Error::Evaluation(format!(
                "the saved-predictions file {}: its header names another dataset ({named}; \
                 this one has {identity})",
                saved.path
            )));
        }
    }
    // Frames a sample stacks, which sets the files it reads.
    let frames = match (&config, source) {
        (Some(cfg), _) => cfg.num_frames,
        (None, Source::Raptr(d)) => d.info.num_frames,
        (None, _) => unreachable!("a config unless raptr's layout"),
    };
    let mut sink = save_predictions;
    match (&mut sink, predictor) {
        (None, _) => {}
        (
            Some(sink),
            Predictor::Model {
                estimator, weights, ..
            },
        ) => {
            let header = PredictionsHeader {
                schema_version: SCHEMA_VERSION,
                raptr_version: env!("CARGO_PKG_VERSION").into(),
                dataset: identity.clone(),
                weights: weights.clone(),
                config: estimator.model().config().clone(),
                calibration: calibration.clone(),
            };
            let io = |source| Error::Io {
                path: sink.name.clone(),
                source,
            };
            serde_json::to_writer(&mut *sink.out, &saved::HeaderLine { header: &header })
                .map_err(|e| io(e.into()))?;
            writeln!(sink.out).map_err(io)?;
        }
        (Some(_), Predictor::Saved(_)) => {
            return Err(Error::Options(
                "saved predictions are not saved again: save them from a model's run".into(),
            ))
        }
    }
    // The poses are placed (world, pixels) with the evaluation's calibration.
    let calibrated = match predictor {
        Predictor::Model { estimator, .. } => {
            Some((*estimator).clone().with_calibration(calibration.clone()))
        }
        Predictor::Saved(_) => None,
    };
    let samples = dataset.shard(options.shard);
    let mut run = Run {
        dataset,
        calibration: &calibration,
        skip_bad: options.skip_bad,
        metrics: Metrics::new(joint_names),
        failed: Vec::new(),
        content: Sha256::new(),
        sink,
        workspace: Workspace::default(),
    };
    let mut done = 0;
    for chunk in samples.chunks(options.batch_size) {
        let failed_before = run.failed.len();
        match predictor {
            Predictor::Saved(saved) => {
                for s in chunk {
                    score_saved(&mut run, saved, s, config.as_ref(), frames)?;
                }
            }
            Predictor::Model { options: infer, .. } => {
                let estimator = calibrated.as_ref().expect("a model's run");
                let preprocess = options.preprocess.as_ref();
                infer_batch(&mut run, estimator, infer, preprocess, chunk, frames)?;
            }
        }
        done += chunk.len();
        if let Some(callback) = progress.as_mut() {
            let state = Progress {
                done,
                total: samples.len(),
                failed: &run.failed[failed_before..],
            };
            if callback(state).is_break() {
                return Err(Error::Cancelled);
            }
        }
    }
    let model_options = match predictor {
        Predictor::Model { options, .. } => Some(*options),
        Predictor::Saved(_) => None,
    };
    Ok(EvalReport {
        schema_version: SCHEMA_VERSION,
        dataset: dataset.dir().display().to_string(),
        identity,
        weights: match predictor {
            Predictor::Model { weights, .. } => Some(weights.clone()),
            Predictor::Saved(_) => None,
        },
        predictions: match predictor {
            Predictor::Saved(saved) => Some(saved.path.clone()),
            Predictor::Model { .. } => None,
        },
        settings: EvalSettings {
            threshold: model_options.map(|o| o.threshold),
            max_people: model_options.and_then(|o| o.max_people),
            max_non_finite: model_options.map(|o| o.max_non_finite),
            calibration: calibration.clone(),
            preprocess: options.preprocess.clone(),
            split_sha256: dataset.split_sha256().map(str::to_string),
        },
        shards: vec![options.shard.to_string()],
        content_sha256: vec![hex(&run.content.finalize())],
        failed: run.failed,
        report: run.metrics,
    })
}

/// Scores sample `s`'s saved predictions.
fn score_saved(
    run: &mut Run,
    saved: &SavedPredictions,
    s: &SampleRef,
    config: Option<&crate::Config>,
    frames: usize,
) -> Result<()> {
    let source = run.dataset.source();
    let key = run.dataset.sample_key(&s.name).unwrap_or_default();
    let outcome = saved.outcome(&key).ok_or_else(|| {
        Error::Evaluation(format!(
            "the saved predictions have no entry for {} ({key})",
            s.name
        ))
    })?;
    let labels = match (source, config) {
        (Source::Raptr(d), _) => d.labels(s.position()),
        (_, Some(cfg)) => source
            .load(s, cfg, run.calibration)
            .map(|(_, labels)| labels),
        (_, None) => unreachable!("a config unless raptr's layout"),
    };
    // Its files' digest once they are known to be there.
    let read = labels.and_then(|l| Ok((l, source.sample_sha256(s, frames)?)));
    let (labels, sha256) = match read {
        Ok(read) => read,
        Err(e) => return run.fail(&s.name, unreadable(e)),
    };
    if let Some(predicted_from) = saved.input_sha256(&key).filter(|p| *p != sha256) {
        return Err(Error::Evaluation(format!(
            "saved predictions: {} was predicted from an input of SHA-256 {predicted_from}, the \
             dataset's sample has {sha256}: predictions of another dataset",
            s.name
        )));
    }
    run.read(&s.name, &sha256);
    match outcome {
        Ok(predictions) => {
            run.score(predictions, &labels);
            Ok(())
        }
        Err(e) => run.fail(&s.name, e.clone()),
    }
}

/// A sample read for inference: its recording day, maps, labels, name and digest.
struct Loaded<'s> {
    day: Option<u32>,
    maps: Heatmaps,
    labels: Labels,
    name: &'s str,
    sha256: String,
}

/// Reads a batch of samples and runs the model on them, the samples of one recording day in
/// one forward pass (they share the preprocessing).
fn infer_batch(
    run: &mut Run,
    estimator: &Estimator,
    options: &InferOptions,
    preprocess: Option<&ViewPreprocess>,
    chunk: &[SampleRef],
    frames: usize,
) -> Result<()> {
    let source = run.dataset.source();
    let cfg = estimator.model().config();
    let mut loaded: Vec<Loaded> = Vec::new();
    for s in chunk {
        // Its files' digest once they are known to be there.
        let read = source
            .load(s, cfg, run.calibration)
            .and_then(|(maps, labels)| Ok((maps, labels, source.sample_sha256(s, frames)?)));
        match read {
            Ok((maps, labels, sha256)) => {
                run.read(&s.name, &sha256);
                loaded.push(Loaded {
                    day: s.day,
                    maps,
                    labels,
                    name: &s.name,
                    sha256,
                });
            }
            Err(e) => {
                let error = unreadable(e);
                run.save(&s.name, None, Err(&error))?;
                run.fail(&s.name, error)?;
            }
        }
    }
    for group in loaded.chunk_by(|a, b| a.day == b.day) {
        let stack = |view: fn(&Heatmaps) -> ndarray::ArrayView4<f32>| {
            concatenate(
                Axis(0),
                &group.iter().map(|g| view(&g.maps)).collect::<Vec<_>>(),
            )
            .map_err(|e| Error::Input(format!("stacking a batch: {e}")))
        };
        let hor = stack(|m| m.hor.view())?;
        let ver = stack(|m| m.ver.view())?;
        let preprocess = match preprocess {
            Some(p) => p,
            None => cfg.preprocess_for_day(group[0].day)?,
        };
        let outcomes = estimator.infer_in(&hor, &ver, preprocess, options, &mut run.workspace)?;
        for (sample, outcome) in group.iter().zip(outcomes) {
            let poses = match outcome {
                Ok(poses) => poses,
                Err(e) => {
                    run.save(sample.name, Some(&sample.sha256), Err(&e))?;
                    run.fail(sample.name, e)?;
                    continue;
                }
            };
            run.save(sample.name, Some(&sample.sha256), Ok(&poses))?;
            let predictions: Vec<Prediction> = poses
                .into_iter()
                .map(|p| Prediction {
                    joints: p.joints.iter().map(|j| j.radar).collect(),
                    pixels: p.joints.iter().map(|j| j.pixel).collect(),
                })
                .collect();
            run.score(&predictions, &sample.labels);
        }
    }
    Ok(())
}
