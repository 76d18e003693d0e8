//! Command-line flags, and the one step that turns them into settings.

use std::path::PathBuf;

use clap::{Parser, ValueEnum};
use raptr::config::ViewPreprocess;
use raptr::coords::Calibration;
use raptr::weights::WeightFile;
use raptr::{Estimator, InferOptions, Model};
use sha2::{Digest, Sha256};

use crate::Failure;

/// The bundled demo model (random weights: its poses mean nothing).
const BUNDLED_MODEL: &[u8] = include_bytes!("../../../weights/bundled/model.safetensors");
/// The bundled calibration: MMVR's axis ranges and camera intrinsics, illustrative extrinsics.
const BUNDLED_CALIBRATION: &str = include_str!("../../../weights/fixtures/calib.json");

/// Output formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// One JSON document: a header and every sample.
    Json,
    /// JSON lines: the header, then one line per sample.
    Jsonl,
    /// One row per joint of every reported pose.
    Csv,
}

/// Estimate 3D human poses from radar heatmaps with a RAPTR model.
///
/// Each INPUT is an .npz file with keys `hor` and `ver` (or MMVR's `hm_hori` and `hm_vert`),
/// each [T, D, L] for one sample or [B, T, D, L] for several, in f32, f64 or f16. Values are
/// raw radar power: the model's preprocessing (log, NaN fill, mean/std) is applied here.
///
/// Without --weights the bundled demo model is used: it has random weights, so its poses are
/// meaningless; export your trained model with weights/export.py and pass it with --weights.
#[derive(Debug, Parser)]
#[command(name = "raptr-infer", version, about, long_about)]
pub struct Cli {
    /// Input .npz files (one or more).
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,
    /// Where to write the poses; `-` for standard output.
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    pub format: Format,
    /// Weight file: .safetensors, or .onnx (a torch.onnx export of the model); defaults to the
    /// bundled demo model.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Config JSON for an .onnx weight file without `raptr_config` in its metadata (default: the
    /// metadata, else a .json next to the .onnx file).
    #[arg(long, value_name = "FILE", requires = "weights")]
    pub onnx_config: Option<PathBuf>,
    /// Calibration JSON (axis ranges, radar-to-world, camera); defaults to the bundled one.
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// Preprocessing JSON ({"hor": {log, nan_fill, mean, std}, "ver": {...}}) replacing the
    /// model's, e.g. another recording day's statistics.
    #[arg(long, value_name = "FILE")]
    pub preprocess: Option<PathBuf>,
    /// Report poses with score >= this.
    #[arg(long, default_value_t = 0.5, value_name = "SCORE")]
    pub threshold: f32,
    /// Report at most this many poses per sample (highest scores first).
    #[arg(long, value_name = "N")]
    pub max_people: Option<usize>,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Samples per forward pass.
    #[arg(long, default_value_t = 8, value_name = "N")]
    pub batch_size: usize,
    /// Also report the pose decoder's joints, before the joint decoder's refinement.
    #[arg(long)]
    pub initial_poses: bool,
    /// No progress bar.
    #[arg(short, long)]
    pub quiet: bool,
}

/// Where the weights came from, for the report header.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WeightsInfo {
    /// The file, or `<bundled demo model>`.
    pub path: String,
    /// SHA-256 of the file's bytes.
    pub sha256: String,
    /// Storage dtype.
    pub dtype: String,
}

/// Validated settings of one run.
pub struct Settings {
    pub inputs: Vec<PathBuf>,
    pub output: PathBuf,
    pub format: Format,
    pub batch_size: usize,
    pub options: InferOptions,
    pub quiet: bool,
    pub estimator: Estimator,
    pub weights: WeightsInfo,
}

fn usage(msg: String) -> Failure {
    Failure {
        code: crate::EXIT_BAD_INPUT,
        error: anyhow::anyhow!(msg),
    }
}

#[cfg(feature = "onnx")]
fn read_onnx_weights(
    path: &std::path::Path,
    config: Option<&std::path::Path>,
) -> Result<WeightFile, Failure> {
    Ok(raptr::onnx::read_onnx(path, config)?)
}

#[cfg(not(feature = "onnx"))]
fn read_onnx_weights(
    path: &std::path::Path,
    _: Option<&std::path::Path>,
) -> Result<WeightFile, Failure> {
    Err(usage(format!(
        "{}: this build has no ONNX support (feature `onnx`)",
        path.display()
    )))
}

fn sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl Settings {
    /// Checks the flags, sets the thread count, loads the model and calibration.
    pub fn resolve(cli: Cli) -> Result<Self, Failure> {
        if !(cli.threshold.is_finite() && (0.0..=1.0).contains(&cli.threshold)) {
            return Err(usage(format!(
                "--threshold {} must be within [0, 1]",
                cli.threshold
            )));
        }
        if cli.batch_size == 0 {
            return Err(usage("--batch-size must be at least 1".into()));
        }
        if let Some(threads) = cli.threads {
            if threads == 0 {
                return Err(usage("--threads must be at least 1".into()));
            }
            // candle's matmul reads RAYON_NUM_THREADS; set both before any pool starts.
            std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build_global()
                .map_err(|e| usage(format!("--threads: {e}")))?;
        }
        let (weight_file, weights) = match &cli.weights {
            Some(path) => {
                let bytes = std::fs::read(path).map_err(|source| raptr::Error::Io {
                    path: path.clone(),
                    source,
                })?;
                let wf = if path
                    .extension()
                    .is_some_and(|e| e.eq_ignore_ascii_case("onnx"))
                {
                    read_onnx_weights(path, cli.onnx_config.as_deref())?
                } else {
                    WeightFile::from_bytes(&bytes, path)?
                };
                let dtype = format!("{:?}", wf.dtype).to_lowercase();
                (
                    wf,
                    WeightsInfo {
                        path: path.display().to_string(),
                        sha256: sha256(&bytes),
                        dtype,
                    },
                )
            }
            None => {
                let wf = WeightFile::from_bytes(BUNDLED_MODEL, "<bundled demo model>".as_ref())?;
                (
                    wf,
                    WeightsInfo {
                        path: "<bundled demo model>".into(),
                        sha256: sha256(BUNDLED_MODEL),
                        dtype: "f32".into(),
                    },
                )
            }
        };
        let model = Model::from_weights(weight_file)?;
        let calibration = match &cli.calib {
            Some(path) => Calibration::load(path)?,
            None => Calibration::from_json(BUNDLED_CALIBRATION)?,
        };
        let mut estimator = Estimator::new(model, calibration);
        if let Some(path) = &cli.preprocess {
            let text = std::fs::read_to_string(path).map_err(|source| raptr::Error::Io {
                path: path.clone(),
                source,
            })?;
            let pre: ViewPreprocess = serde_json::from_str(&text)
                .map_err(|e| usage(format!("--preprocess {}: {e}", path.display())))?;
            pre.check()?;
            estimator = estimator.with_preprocess(pre);
        }
        Ok(Self {
            inputs: cli.inputs,
            output: cli.output,
            format: cli.format,
            batch_size: cli.batch_size,
            options: InferOptions {
                threshold: cli.threshold,
                max_people: cli.max_people,
                initial_poses: cli.initial_poses,
            },
            quiet: cli.quiet,
            estimator,
            weights,
        })
    }
}
