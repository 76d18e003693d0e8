//! Command-line flags, and the steps that turn them into settings.

use std::path::{Path, PathBuf};

use clap::{Args, Parser, Subcommand, ValueEnum};
use raptr::config::ViewPreprocess;
use raptr::coords::Calibration;
use raptr::weights::WeightFile;
use raptr::{bundled, Estimator, InferOptions, KernelPath, LoadOptions, Model, KERNELS_VAR};

use crate::Failure;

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
/// Without --weights the bundled demo model is used: it was trained on synthetic scenes only
/// (`raptr-infer synth`), for demonstration, not for real radar data; export your trained model
/// with weights/export.py and pass it with --weights.
///
/// `raptr-infer synth` writes a labelled synthetic dataset, `raptr-infer eval` evaluates a model
/// (or saved predictions) on one, and `raptr-infer eval-merge` combines shard reports;
/// `raptr-infer heatmaps` turns raw radar captures into input heatmaps and
/// `raptr-infer simulate-raw` writes simulated captures; `raptr-infer render` draws a sample
/// with its poses.
#[derive(Debug, Parser)]
#[command(
    name = "raptr-infer",
    version,
    about,
    long_about,
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
pub struct Cli {
    /// A dataset command instead of inference.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Inference on heatmap files.
    #[command(flatten)]
    pub infer: InferArgs,
}

/// The dataset commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Write a labelled synthetic dataset (raptr's layout) for demos and tests.
    Synth(SynthArgs),
    /// Evaluate a model, or saved predictions, on a dataset; prints the metrics table.
    Eval(EvalArgs),
    /// Combine shard reports of `eval --shard` into the report of the whole.
    EvalMerge(MergeArgs),
    /// Estimate poses of live frame pairs from standard input or a TCP connection, a JSON line
    /// per frame.
    Stream(crate::stream::StreamArgs),
    /// Show a weight file (safetensors or ONNX): its config, its tensors and, for ONNX, which
    /// initializer and transform gave each; exits 2 with every problem if it does not load.
    Inspect(crate::inspect::InspectArgs),
    /// Turn raw radar captures (TI DCA1000) into the model's input heatmaps (.npz).
    #[cfg(feature = "radar")]
    Heatmaps(crate::radar::HeatmapsArgs),
    /// Write simulated raw captures (DCA1000 .bin) of moving point reflectors.
    #[cfg(feature = "radar")]
    SimulateRaw(crate::radar::SimulateRawArgs),
    /// Draw one sample: its heatmaps with the predicted (and labelled) skeletons, a 3D view and
    /// the camera's image plane, as PNG or SVG.
    #[cfg(feature = "render")]
    Render(crate::render::RenderArgs),
}

/// Inference on heatmap files.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Input .npz files (one or more).
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,
    /// Where to write the poses; `-` for standard output.
    #[arg(short, long, value_name = "FILE", required = true)]
    pub output: Option<PathBuf>,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    pub format: Format,
    /// Also report the pose decoder's joints, before the joint decoder's refinement.
    #[arg(long)]
    pub initial_poses: bool,
    /// The model and how to run it.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Batches and failed samples.
    #[command(flatten)]
    pub batch: BatchArgs,
}

/// The model, its calibration and how to run it.
#[derive(Debug, Args)]
pub struct ModelArgs {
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
    /// Report poses whose confidence σ(score) is >= SCORE, within [0, 1].
    #[arg(
        long,
        default_value_t = 0.5,
        value_name = "SCORE",
        allow_negative_numbers = true
    )]
    pub threshold: f32,
    /// A sample fails when more than this fraction of a view's values is not finite after the
    /// log (NaN, infinity, a log of 0 or of a negative value), within [0, 1].
    #[arg(
        long,
        default_value_t = 0.5,
        value_name = "FRACTION",
        allow_negative_numbers = true
    )]
    pub max_non_finite: f64,
    /// Report at most this many poses per sample (highest scores first).
    #[arg(long, value_name = "N")]
    pub max_people: Option<usize>,
    /// Worker threads of the model's own pool, 1 to 1024 (default: rayon's global pool, all
    /// cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Kernel path: avx512, avx2, neon or portable (default: $RAPTR_KERNELS, else the fastest
    /// this CPU runs). A path this CPU cannot run is refused.
    #[arg(long, value_name = "PATH")]
    pub kernels: Option<String>,
    /// No progress bar.
    #[arg(short, long)]
    pub quiet: bool,
}

/// How a run over many samples goes: batches, and what a failed sample does.
#[derive(Debug, Args)]
pub struct BatchArgs {
    /// Report a failed sample (unreadable, non-finite) with its error and go on; without it the
    /// first failed sample stops the run (exit 2) and no output is written.
    #[arg(long)]
    pub skip_bad: bool,
    /// Samples per forward pass.
    #[arg(long, default_value_t = 8, value_name = "N")]
    pub batch_size: usize,
}

impl BatchArgs {
    /// The batch size, checked.
    pub fn batch_size(&self) -> Result<usize, Failure> {
        match self.batch_size {
            0 => Err(usage("--batch-size must be at least 1".into())),
            n => Ok(n),
        }
    }
}

/// `synth`: a labelled synthetic dataset.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Number of samples.
    #[arg(short = 'n', long, default_value_t = 64)]
    pub count: usize,
    /// Output folder (created; must not hold a dataset already).
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Seed: the same seed gives the same dataset.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Most people per sample.
    #[arg(long, default_value_t = 3)]
    pub max_people: usize,
    /// Take map shapes and joints from this weight file (default: the bundled model).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Calibration for the scene and labels (default: the bundled one).
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
}

/// `eval`: metrics on a dataset.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset folder: raptr's layout (`dataset.json`, from `synth`), MMVR's
    /// (`P1|P2/dXsY/NNN/FFFFF_*.npz`) or HIBER's (`CATEGORY/{HORIZONTAL,VERTICAL}_HEATMAPS/...`).
    #[arg(value_name = "DATASET")]
    pub dataset: PathBuf,
    /// Evaluate these saved predictions instead of running a model: a raptr-infer report (JSON
    /// or JSON lines) for raptr's layout, or what `--save-predictions` wrote for any layout.
    #[arg(long, value_name = "FILE", conflicts_with = "save_predictions")]
    pub predictions: Option<PathBuf>,
    /// Also write every sample's poses (or error) as JSON lines, keyed by the sample's name
    /// relative to DATASET: `--predictions` scores them again without the model.
    #[arg(long, value_name = "FILE")]
    pub save_predictions: Option<PathBuf>,
    /// Evaluate only shard i of n (samples whose index is i modulo n), e.g. `--shard 0/4`.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Write the JSON report here (sums and counts, mergeable with eval-merge).
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Keep only the MMVR segments or HIBER sequences listed in this file (one path relative to
    /// DATASET per line; `#` starts a comment), e.g. an official split.
    #[arg(long, value_name = "FILE")]
    pub split: Option<PathBuf>,
    /// Also draw the per-joint MPJPE, the error against depth and the error's cumulative
    /// distribution into this folder (created), each as PNG and SVG.
    #[cfg(feature = "render")]
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
    /// The model and how to run it.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Batches and failed samples.
    #[command(flatten)]
    pub batch: BatchArgs,
}

/// `eval-merge`: shard reports into one.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// Shard reports written by `eval --shard i/n -o FILE`.
    #[arg(required = true, value_name = "REPORT")]
    pub reports: Vec<PathBuf>,
    /// Write the merged JSON report here.
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Merge an incomplete set of shards; the table then says "k of n shards".
    #[arg(long)]
    pub partial: bool,
}

/// Where the weights came from, for report headers.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct WeightsInfo {
    /// The file, or `<bundled demo model>`.
    pub path: String,
    /// SHA-256 of the file's bytes.
    pub sha256: String,
    /// Every storage dtype of its tensors (f32, f16, bf16).
    pub dtypes: Vec<String>,
}

/// One input file, for report headers: a figure of it is checked against these.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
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
    /// Checks `path` against `cfg` and hashes it (read once more, streaming).
    pub fn of(path: &Path, cfg: &raptr::Config) -> Result<Self, Failure> {
        let reader = raptr::input::HeatmapReader::open(path, cfg)?;
        Ok(Self {
            file: path.display().to_string(),
            sha256: file_sha256(path)?,
            samples: reader.len(),
            hor_shape: [cfg.num_frames, cfg.hor_shape[0], cfg.hor_shape[1]],
            ver_shape: [cfg.num_frames, cfg.ver_shape[0], cfg.ver_shape[1]],
            keys: reader.keys().map(str::to_string).to_vec(),
        })
    }
}

/// SHA-256 of a file's bytes.
pub fn file_sha256(path: &Path) -> Result<String, Failure> {
    Ok(raptr::digest::file_sha256(path)?)
}

/// Validated settings of one inference run.
pub struct Settings {
    pub inputs: Vec<PathBuf>,
    /// What the header says of each input.
    pub input_infos: Vec<InputInfo>,
    pub output: PathBuf,
    pub format: Format,
    pub batch_size: usize,
    pub options: InferOptions,
    pub skip_bad: bool,
    pub quiet: bool,
    pub estimator: Estimator,
    pub weights: WeightsInfo,
}

/// A bad-usage failure (exit 2) with this message.
pub fn usage(msg: String) -> Failure {
    Failure::bad_input(anyhow::anyhow!(msg))
}

#[cfg(feature = "onnx")]
fn read_onnx_weights(path: &Path, config: Option<&Path>) -> Result<WeightFile, Failure> {
    Ok(raptr::onnx::read_onnx(path, config)?)
}

#[cfg(not(feature = "onnx"))]
fn read_onnx_weights(path: &Path, _: Option<&Path>) -> Result<WeightFile, Failure> {
    Err(usage(format!(
        "{}: this build has no ONNX support (feature `onnx`)",
        path.display()
    )))
}

/// Reads a weight file (or the bundled model) with what the report header says of it.
pub fn load_weights(
    path: Option<&Path>,
    onnx_config: Option<&Path>,
) -> Result<(WeightFile, WeightsInfo), Failure> {
    match path {
        Some(path) => {
            let onnx = path
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("onnx"));
            if let (false, Some(config)) = (onnx, onnx_config) {
                return Err(usage(format!(
                    "--onnx-config {} is for .onnx weights; {} is read as safetensors, whose \
                     config is in its own header",
                    config.display(),
                    path.display()
                )));
            }
            let wf = if onnx {
                read_onnx_weights(path, onnx_config)?
            } else {
                WeightFile::read_safetensors(path)?
            };
            let dtypes = wf.dtypes.iter().map(|d| d.as_str().to_string()).collect();
            Ok((
                wf,
                WeightsInfo {
                    path: path.display().to_string(),
                    sha256: file_sha256(path)?,
                    dtypes,
                },
            ))
        }
        None => {
            let info = WeightsInfo {
                path: bundled::MODEL_NAME.into(),
                sha256: raptr::digest::sha256(bundled::MODEL),
                dtypes: vec!["f32".into()],
            };
            Ok((bundled::weights()?, info))
        }
    }
}

/// Reads a calibration file, or the bundled one.
pub fn load_calibration(path: Option<&Path>) -> Result<Calibration, Failure> {
    Ok(match path {
        Some(path) => Calibration::load(path)?,
        None => bundled::calibration()?,
    })
}

/// The bundled calibration of a dataset layout: HIBER's for `hiber`, MMVR's otherwise.
pub fn bundled_calibration(layout: &str) -> Result<Calibration, Failure> {
    Ok(match layout {
        "hiber" => bundled::hiber_calibration()?,
        _ => bundled::calibration()?,
    })
}

impl ModelArgs {
    /// The files these flags name: weights, their ONNX config, calibration, preprocessing.
    pub fn files(&self) -> [Option<&Path>; 4] {
        [
            &self.weights,
            &self.onnx_config,
            &self.calib,
            &self.preprocess,
        ]
        .map(|p| p.as_deref())
    }

    /// Checks the flags, loads the model (on its own pool of `--threads` workers), calibration
    /// and preprocessing.
    pub fn load(&self) -> Result<(Estimator, InferOptions, WeightsInfo), Failure> {
        let in_unit_range = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        for (flag, shown, ok) in [
            (
                "--threshold",
                self.threshold.to_string(),
                in_unit_range(self.threshold.into()),
            ),
            (
                "--max-non-finite",
                self.max_non_finite.to_string(),
                in_unit_range(self.max_non_finite),
            ),
        ] {
            if !ok {
                return Err(usage(format!("{flag} {shown} must be within [0, 1]")));
            }
        }
        let kernels = match &self.kernels {
            Some(name) => KernelPath::from_name(name).map_err(|e| usage(format!("--kernels: {e}"))),
            None => KernelPath::from_env().map_err(|e| usage(format!("{KERNELS_VAR}: {e}"))),
        }?;
        let load_options = LoadOptions {
            kernels,
            threads: self.threads,
        };
        // Before any file is read: `--threads 100000` is refused at once.
        // The library's messages name the option (`threads ...`): here it is a flag.
        load_options.validate().map_err(|e| match e {
            raptr::Error::Options(m) => usage(format!("--{m}")),
            other => other.into(),
        })?;
        let (weight_file, weights) =
            load_weights(self.weights.as_deref(), self.onnx_config.as_deref())?;
        let model = Model::from_weights_with(weight_file, &load_options)?;
        let mut estimator = Estimator::new(model, load_calibration(self.calib.as_deref())?);
        if let Some(path) = &self.preprocess {
            let text = std::fs::read_to_string(path).map_err(|source| raptr::Error::Io {
                path: path.clone(),
                source,
            })?;
            let pre: ViewPreprocess = serde_json::from_str(&text)
                .map_err(|e| usage(format!("--preprocess {}: {e}", path.display())))?;
            pre.check()
                .map_err(|e| usage(format!("--preprocess {}: {e}", path.display())))?;
            estimator = estimator.with_preprocess(pre);
        }
        let options = InferOptions {
            threshold: self.threshold,
            max_people: self.max_people,
            initial_poses: false,
            max_non_finite: self.max_non_finite,
        };
        Ok((estimator, options, weights))
    }
}

impl Settings {
    /// Resolves the inference flags.
    pub fn resolve(args: InferArgs) -> Result<Self, Failure> {
        let output = args
            .output
            .expect("clap requires --output without a subcommand");
        let inputs: Vec<Option<&Path>> = args.inputs.iter().map(|p| Some(p.as_path())).collect();
        let named = args.model.files();
        crate::output::refuse_input_as_output("-o", &output, &[&inputs[..], &named[..]].concat())?;
        let (estimator, mut options, weights) = args.model.load()?;
        options.initial_poses = args.initial_poses;
        let cfg = estimator.model().config();
        // With --skip-bad an unreadable input is left out of the header; its entry in the
        // report says why (as `eval --skip-bad` lists an unreadable sample).
        let mut input_infos = Vec::new();
        for path in &args.inputs {
            match InputInfo::of(path, cfg) {
                Ok(info) => input_infos.push(info),
                Err(_) if args.batch.skip_bad => {}
                Err(e) => return Err(e),
            }
        }
        Ok(Self {
            inputs: args.inputs,
            input_infos,
            output,
            format: args.format,
            batch_size: args.batch.batch_size()?,
            options,
            skip_bad: args.batch.skip_bad,
            quiet: args.model.quiet,
            estimator,
            weights,
        })
    }
}

/// `n` with its noun, singular or plural: `1 sample`, `2 samples`.
pub fn count(n: usize, noun: &str) -> String {
    match n {
        1 => format!("1 {noun}"),
        _ => format!("{n} {noun}s"),
    }
}
