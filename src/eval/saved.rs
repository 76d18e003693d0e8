//! Saved predictions: what `eval --save-predictions` writes (a header line naming the model
//! and the dataset, then one [`crate::report::SampleEntry`] a sample), and their reading back, also from an
//! inference report (raptr's layout), for scoring without the model.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{DatasetIdentity, EvalDataset};
use crate::config::Config;
use crate::coords::Calibration;
use crate::error::{Error, Result, SampleError};
use crate::report::{InputInfo, WeightsInfo};

/// The first line of saved predictions, as `{"header": ...}`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PredictionsHeader {
    /// [`crate::report::SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// The version of raptr that wrote it.
    pub raptr_version: String,
    /// The dataset the predictions are of.
    pub dataset: DatasetIdentity,
    /// The model that made them.
    pub weights: WeightsInfo,
    /// Its config (reading MMVR's and HIBER's labels needs it).
    pub config: Config,
    /// The calibration the poses were placed with.
    pub calibration: Calibration,
}

/// The line that carries a [`PredictionsHeader`].
#[derive(Serialize)]
pub(super) struct HeaderLine<'a> {
    pub(super) header: &'a PredictionsHeader,
}

/// A saved pose as the evaluation reads it: the joints' metric radar coordinates and pixels
/// (the rest of a written pose is ignored).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct SavedPose {
    /// The joints, in the config's order.
    pub joints: Vec<SavedJoint>,
}

/// A saved joint: what the metrics use of it.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct SavedJoint {
    /// Metric radar coordinates, metres.
    pub radar: [f64; 3],
    /// Image pixel, when the writer had a camera.
    #[serde(default)]
    pub pixel: Option<[f64; 2]>,
}

/// What a predictions file's header may say: saved predictions name their dataset and model
/// config, an inference report lists its inputs with their digests.
#[derive(Debug, Default, Deserialize)]
struct AnyHeader {
    /// The writer's format version (absent before versions were recorded).
    #[serde(default)]
    schema_version: u32,
    #[serde(default)]
    config: Option<Config>,
    #[serde(default)]
    dataset: Option<DatasetIdentity>,
    #[serde(default)]
    inputs: Vec<InputInfo>,
}

/// A saved sample's predictions, or the error it failed with.
pub type SavedOutcome = std::result::Result<Vec<crate::eval::Prediction>, SampleError>;

/// Saved predictions keyed by dataset sample ([`EvalDataset::sample_key`]).
#[derive(Debug, Clone)]
pub struct SavedPredictions {
    /// The file they were read from, for messages and reports.
    pub path: String,
    /// The config of the model that made them, when the file's header has it.
    pub config: Option<Config>,
    /// The dataset the header names.
    pub dataset: Option<DatasetIdentity>,
    by_key: HashMap<String, SavedOutcome>,
    /// The SHA-256 of the input each prediction was made from, where the file says: a saved
    /// line's `sha256`, or the report header's entry for the sample's file.
    input_sha256: HashMap<String, String>,
}

impl SavedPredictions {
    /// Reads saved predictions (or an inference report) for the samples of `dataset`.
    pub fn read(path: &Path, dataset: &EvalDataset) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let fail = |m: String| Error::Input(format!("saved predictions {}: {m}", path.display()));
        let read = crate::report::read_report::<AnyHeader, SavedPose>(&text)
            .map_err(|e| fail(e.to_string()))?;
        let header = read.header;
        if header.schema_version > crate::report::SCHEMA_VERSION {
            return Err(fail(format!(
                "written by a newer raptr (schema version {}; this one reads up to {})",
                header.schema_version,
                crate::report::SCHEMA_VERSION
            )));
        }
        if let Some(cfg) = &header.config {
            cfg.validate()
                .map_err(|e| fail(format!("its header's {e}")))?;
        }
        // An inference report's header lists each input file with its SHA-256.
        let file_sha256: HashMap<&str, &str> = header
            .inputs
            .iter()
            .map(|i| (i.file.as_str(), i.sha256.as_str()))
            .collect();
        let mut by_key = HashMap::new();
        let mut input_sha256 = HashMap::new();
        for s in read.samples {
            let file = &s.file;
            let key = dataset
                .sample_key(file)
                .ok_or_else(|| fail(format!("{file}: not a dataset sample name (NNNNN.npz)")))?;
            if let Some(sha) = s
                .sha256
                .as_deref()
                .or(file_sha256.get(file.as_str()).copied())
            {
                input_sha256.insert(key.clone(), sha.to_string());
            }
            let outcome = match (s.error, s.poses) {
                (Some(error), _) => Err(error),
                (None, Some(poses)) => Ok(poses
                    .into_iter()
                    .map(|p| {
                        let pixels: Option<Vec<[f64; 2]>> =
                            p.joints.iter().map(|j| j.pixel).collect();
                        crate::eval::Prediction {
                            joints: p.joints.iter().map(|j| j.radar).collect(),
                            pixels,
                        }
                    })
                    .collect()),
                (None, None) => return Err(fail(format!("{file}: no `poses`"))),
            };
            by_key.insert(key, outcome);
        }
        Ok(Self {
            path: path.display().to_string(),
            config: header.config,
            dataset: header.dataset,
            by_key,
            input_sha256,
        })
    }

    /// The saved outcome of the sample with `key`.
    pub fn outcome(&self, key: &str) -> Option<&SavedOutcome> {
        self.by_key.get(key)
    }

    /// The SHA-256 of the input the sample with `key` was predicted from, where recorded.
    pub fn input_sha256(&self, key: &str) -> Option<&str> {
        self.input_sha256.get(key).map(String::as_str)
    }
}
