//! The reports raptr writes, as types: the inference report (its header, one entry a sample and
//! the summary) and a stream line. Every writer and reader goes through these types (never
//! through an untyped JSON value), so an `f32` prints as the shortest text that reads back to
//! it, and what is written reads back equal. Their JSON schemas are `schema/` in the
//! repository; the evaluation's own reports are in [`crate::eval`].

use std::path::Path;

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::config::{Config, ViewPreprocess};
use crate::coords::Calibration;
use crate::error::{Error, Result, SampleError};
use crate::estimator::{Estimator, InferOptions, Pose};
use crate::weights::WeightFile;

/// The version of the report formats (the inference report, the evaluation report, the
/// saved-prediction file, the stream line); each header carries it. It changes when a field
/// changes meaning or goes away; new fields come with it unchanged.
pub const SCHEMA_VERSION: u32 = 1;

/// Where the weights came from, for report headers.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct WeightsInfo {
    /// The file, or [`crate::bundled::MODEL_NAME`].
    pub path: String,
    /// SHA-256 of the file's bytes.
    pub sha256: String,
    /// Every storage dtype of its tensors (f32, f16, bf16).
    pub dtypes: Vec<String>,
}

impl WeightsInfo {
    /// What a header says of `file`, read from `path` (hashed here, read once more).
    pub fn of(path: &Path, file: &WeightFile) -> Result<Self> {
        Ok(Self {
            path: path.display().to_string(),
            sha256: crate::digest::file_sha256(path)?,
            dtypes: file.dtypes.iter().map(|d| d.as_str().to_string()).collect(),
        })
    }

    /// What a header says of the bundled demo model.
    pub fn bundled() -> Self {
        Self {
            path: crate::bundled::MODEL_NAME.into(),
            sha256: crate::digest::sha256(crate::bundled::MODEL),
            dtypes: vec!["f32".into()],
        }
    }
}

/// One input file, for report headers: a figure of it is checked against these.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InputInfo {
    /// The path as given (the samples' `file`).
    pub file: String,
    /// SHA-256 of the file's bytes.
    pub sha256: String,
    /// Samples in the file.
    pub samples: usize,
    /// `[T, D, W]` of one sample.
    pub hor_shape: [usize; 3],
    /// `[T, D, H]` of one sample.
    pub ver_shape: [usize; 3],
    /// The archive keys read: `[horizontal, vertical]` (`hor`, `ver` or `hm_hori`,
    /// `hm_vert`); empty in reports written before they were recorded.
    #[serde(default)]
    pub keys: Vec<String>,
}

impl InputInfo {
    /// Checks `path` against `cfg` (its keys and shapes) and hashes it (read once more,
    /// streaming).
    pub fn of(path: &Path, cfg: &Config) -> Result<Self> {
        let reader = crate::input::HeatmapReader::open(path, cfg)?;
        Ok(Self {
            file: path.display().to_string(),
            sha256: crate::digest::file_sha256(path)?,
            samples: reader.len(),
            hor_shape: [cfg.num_frames, cfg.hor_shape[0], cfg.hor_shape[1]],
            ver_shape: [cfg.num_frames, cfg.ver_shape[0], cfg.ver_shape[1]],
            keys: reader.keys().map(str::to_string).to_vec(),
        })
    }
}

/// The header of an inference report: what a run used, enough to reproduce it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ReportHeader {
    /// [`SCHEMA_VERSION`] of the writer (absent before versions were recorded).
    #[serde(default)]
    pub schema_version: u32,
    /// The version of raptr that wrote it.
    pub raptr_version: String,
    /// The kernel path that ran the model (`avx512`, `avx2`, `neon`, `portable`).
    pub kernels: String,
    /// The weights.
    pub weights: WeightsInfo,
    /// Every input file, in the order given.
    pub inputs: Vec<InputInfo>,
    /// The model's config.
    pub config: Config,
    /// The preprocessing applied.
    pub preprocess: ViewPreprocess,
    /// The calibration the poses were placed with.
    pub calibration: Calibration,
    /// [`InferOptions::threshold`].
    pub threshold: f32,
    /// [`InferOptions::max_people`].
    pub max_people: Option<usize>,
}

impl ReportHeader {
    /// The header of a run of `estimator` with `options` over `inputs`.
    pub fn new(
        estimator: &Estimator,
        options: &InferOptions,
        weights: WeightsInfo,
        inputs: Vec<InputInfo>,
    ) -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            raptr_version: env!("CARGO_PKG_VERSION").into(),
            kernels: estimator.model().kernels().to_string(),
            weights,
            inputs,
            config: estimator.model().config().clone(),
            preprocess: estimator.preprocess().clone(),
            calibration: estimator.calibration().clone(),
            threshold: options.threshold,
            max_people: options.max_people,
        }
    }
}

/// One sample's entry in a report (and a line of saved predictions): its poses, or its error
/// (never both). `P` is the pose type: [`Pose`] as written; a reader that needs less (saved
/// predictions need only the joints) reads a lighter one.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SampleEntry<P = Pose> {
    /// The input file (or, in saved predictions, the dataset sample's key).
    pub file: String,
    /// Index of the sample inside the file.
    #[serde(default)]
    pub index: usize,
    /// Poses above the threshold, highest score first.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub poses: Option<Vec<P>>,
    /// Why the sample has no poses (a failed sample a run went on without).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<SampleError>,
    /// SHA-256 of the input the sample was read from, where the writer knows it (saved
    /// predictions: the digest of the dataset sample's files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
}

impl SampleEntry {
    /// The entry of sample `index` of `file` with its outcome (`SampleOutcome::as_deref`).
    pub fn new(
        file: &str,
        index: usize,
        outcome: std::result::Result<&[Pose], &SampleError>,
    ) -> Self {
        Self {
            file: file.into(),
            index,
            poses: outcome.ok().map(<[Pose]>::to_vec),
            error: outcome.err().cloned(),
            sha256: None,
        }
    }
}

/// How many samples a report holds, and how many of them failed.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct Summary {
    /// Samples in the report.
    pub samples: usize,
    /// Samples with an error instead of poses.
    pub failed: usize,
}

/// A report read back: its header and its sample entries. `H` is the header type (a reader may
/// take only the fields it needs), `P` the pose type.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadReport<H, P = Pose> {
    /// The header (the JSON document's top-level fields, or the first line's `header`).
    pub header: H,
    /// Every sample entry, in order.
    pub samples: Vec<SampleEntry<P>>,
    /// The summary, when the report has one.
    pub summary: Option<Summary>,
}

/// A JSON report: the header's fields, then `samples` and `summary`.
#[derive(Deserialize)]
struct JsonReport<H, P> {
    #[serde(flatten)]
    header: H,
    samples: Vec<SampleEntry<P>>,
    #[serde(default)]
    summary: Option<Summary>,
}

/// The first line of a JSON-lines report.
#[derive(Deserialize)]
struct HeaderLine<H> {
    header: H,
}

/// The last line of a JSON-lines report.
#[derive(Deserialize)]
struct SummaryLine {
    summary: Summary,
}

/// What a line of a JSON-lines report is, told by its keys.
#[derive(PartialEq)]
enum LineKind {
    Header,
    Summary,
    Sample,
}

/// The kind of `line`, from a probe that reads its keys and skips their values.
fn line_kind(line: &str) -> LineKind {
    #[derive(Deserialize)]
    struct Keys(std::collections::BTreeMap<String, serde::de::IgnoredAny>);
    match serde_json::from_str::<Keys>(line) {
        Ok(k) if k.0.contains_key("header") => LineKind::Header,
        Ok(k) if k.0.contains_key("summary") => LineKind::Summary,
        _ => LineKind::Sample,
    }
}

/// Reads a report, a JSON document (`{header fields..., "samples": [...], "summary": ...}`) or
/// JSON lines (a `{"header": ...}` line, one sample a line, a `{"summary": ...}` line). The
/// error says what is malformed, and on which line.
pub fn read_report<H: DeserializeOwned, P: DeserializeOwned>(
    text: &str,
) -> Result<ReadReport<H, P>> {
    let bad = |m: String| Error::Input(m);
    let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
    if line_kind(first) != LineKind::Header {
        let doc: JsonReport<H, P> = serde_json::from_str(text)
            .map_err(|e| bad(format!("neither a JSON report nor JSON lines: {e}")))?;
        return Ok(ReadReport {
            header: doc.header,
            samples: doc.samples,
            summary: doc.summary,
        });
    }
    let mut header = None;
    let mut samples = Vec::new();
    let mut summary = None;
    let lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    for (n, line) in lines {
        let at = |what: &str, e: serde_json::Error| bad(format!("line {}: {what}: {e}", n + 1));
        let kind = line_kind(line);
        if kind == LineKind::Header {
            if header.is_some() || !samples.is_empty() {
                return Err(bad(format!("line {}: a second header", n + 1)));
            }
            let line: HeaderLine<H> =
                serde_json::from_str(line).map_err(|e| at("the header", e))?;
            header = Some(line.header);
        } else if kind == LineKind::Summary {
            let line: SummaryLine = serde_json::from_str(line).map_err(|e| at("the summary", e))?;
            summary = Some(line.summary);
        } else {
            samples.push(serde_json::from_str(line).map_err(|e| at("a sample", e))?);
        }
    }
    let header =
        header.ok_or_else(|| bad("a JSON-lines report starts with its `header` line".into()))?;
    Ok(ReadReport {
        header,
        samples,
        summary,
    })
}

/// One line of `raptr-infer stream` and `live` (and the C ABI's result JSON): the poses of the
/// window ending at a frame, its error, that the frame was added without inference, or that
/// frames were lost.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StreamLine {
    /// The frame the window ends at.
    pub frame_id: u64,
    /// The frame's capture time, nanoseconds, where the input gives one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp_ns: Option<u64>,
    /// Milliseconds from the frame's arrival to its poses, where measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_ms: Option<f64>,
    /// The frame was added to the window without inference (inference fell behind).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub skipped: bool,
    /// The window's poses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub poses: Option<Vec<Pose>>,
    /// Why the window has no poses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<SampleError>,
    /// The window started afresh at this frame: the frames before it were lost.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub restarted: bool,
    /// Frames `frame_id..frame_id + lost_frames` were lost on a radar (packets missing): no
    /// window ends at them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lost_frames: Option<u64>,
    /// Where a live frame pair's time went.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stages_ms: Option<StageTimes>,
}

/// Where a live frame pair's time went, milliseconds (`raptr-infer live`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageTimes {
    /// From the first bytes of the pair's frames to the last packet of the later one: their
    /// arrival, reassembly and pairing.
    pub reassembly: f64,
    /// Both radars' chains.
    pub chain: f64,
    /// The model on the window (0 for a frame added without inference).
    pub model: f64,
}

impl StreamLine {
    /// This line as one line of JSON (no newline).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a stream line serialises")
    }
}
