//! The dataset commands: `synth`, `eval` and `eval-merge`.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use ndarray::{concatenate, Axis};
use raptr::config::ViewPreprocess;
use raptr::dataset::{write_sample, DatasetInfo, SampleRef, Source, FORMAT};
use raptr::digest::hex;
use raptr::eval::{EvalReport, Labels, Prediction};
use raptr::input::Heatmaps;
use raptr::synth::SceneSpec;
use raptr::{Calibration, SampleError, SampleErrorKind};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::args::{
    bundled_calibration, file_sha256, load_calibration, load_weights, usage, EvalArgs, MergeArgs,
    SynthArgs, WeightsInfo,
};
use crate::output::{refuse_input_as_output, report_samples, write_atomic};
use crate::{progress_bar, Failure};

/// What `eval -o` writes and `eval-merge` reads.
#[derive(Debug, Serialize, Deserialize)]
pub struct EvalOutput {
    /// The dataset folder.
    pub dataset: String,
    /// Which dataset: shards merge only with shards of the same one.
    pub identity: DatasetIdentity,
    /// The model, when one ran (absent with --predictions).
    pub weights: Option<WeightsInfo>,
    /// The predictions file, with --predictions.
    pub predictions: Option<String>,
    /// Everything besides the weights and the dataset that changes the numbers: shards merge
    /// only when it is the same (the kernel path and the batch size are left out: they change
    /// results by rounding alone, within 1e-5).
    pub settings: EvalSettings,
    /// The shards covered (`"i/n"`), `["0/1"]` for a whole run.
    pub shards: Vec<String>,
    /// Per entry of `shards`, the SHA-256 of what that shard read: each sample's key and the
    /// SHA-256 of its files, one a line.
    pub content_sha256: Vec<String>,
    /// Samples that failed and were left out (with --skip-bad).
    pub failed: Vec<FailedSample>,
    /// The metrics, as sums and counts.
    pub report: EvalReport,
}

/// The settings of an evaluation that change its numbers. The inference options are those of
/// the model's run (absent when saved predictions are scored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSettings {
    /// `--threshold`.
    pub threshold: Option<f32>,
    /// `--max-people`.
    pub max_people: Option<usize>,
    /// `--max-non-finite`.
    pub max_non_finite: Option<f64>,
    /// The calibration the labels and poses were placed with.
    pub calibration: Calibration,
    /// `--preprocess`, which replaces the model's (per recording day) preprocessing.
    pub preprocess: Option<ViewPreprocess>,
    /// SHA-256 of the `--split` file, when one kept part of the dataset.
    pub split_sha256: Option<String>,
}

impl EvalSettings {
    /// The first setting in which `other` differs, named with both values.
    fn difference(&self, other: &Self) -> Option<String> {
        let show = |v: &dyn std::fmt::Debug| format!("{v:?}");
        let fields = [
            ("--threshold", show(&self.threshold), show(&other.threshold)),
            (
                "--max-people",
                show(&self.max_people),
                show(&other.max_people),
            ),
            (
                "--max-non-finite",
                show(&self.max_non_finite),
                show(&other.max_non_finite),
            ),
            (
                "the calibration",
                show(&self.calibration),
                show(&other.calibration),
            ),
            (
                "--preprocess",
                show(&self.preprocess),
                show(&other.preprocess),
            ),
            (
                "the --split file (SHA-256)",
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

impl DatasetIdentity {
    fn of(source: &Source, samples: &[SampleRef], dir: &Path) -> Self {
        let mut digest = Sha256::new();
        for s in samples {
            let name = Path::new(&s.name);
            let relative = name.strip_prefix(dir).unwrap_or(name);
            digest.update(relative.to_string_lossy().as_bytes());
            digest.update(b"\n");
        }
        Self {
            layout: source.layout().into(),
            samples: samples.len(),
            sha256: hex(&digest.finalize()),
            content_sha256: source.content_sha256(),
        }
    }
}

/// A dataset sample left out of the metrics, and why.
#[derive(Debug, Serialize, Deserialize)]
pub struct FailedSample {
    /// The sample's name in the dataset.
    pub sample: String,
    /// Its error, as in inference reports.
    pub error: SampleError,
}

/// A sample that could not be read.
fn unreadable(e: raptr::Error) -> SampleError {
    SampleError::new(SampleErrorKind::Unreadable, e.to_string())
}

/// `synth`: renders `count` labelled scenes into raptr's dataset layout. `dataset.json` is
/// written last, so an interrupted run leaves no dataset that looks complete.
pub fn synth(args: SynthArgs) -> Result<(), Failure> {
    let (weights, _) = load_weights(args.weights.as_deref(), None)?;
    let cfg = weights.config;
    let calib = load_calibration(args.calib.as_deref())?;
    if cfg.num_joints != 17 {
        return Err(usage(format!(
            "synth draws COCO-17 skeletons; the model has {} joints",
            cfg.num_joints
        )));
    }
    if args.count == 0 || args.max_people == 0 {
        return Err(usage("-n and --max-people must be at least 1".into()));
    }
    if args.output.join("dataset.json").exists() {
        return Err(usage(format!(
            "{} already holds a dataset",
            args.output.display()
        )));
    }
    std::fs::create_dir_all(&args.output).map_err(|source| raptr::Error::Io {
        path: args.output.clone(),
        source,
    })?;
    let spec = SceneSpec {
        frames: cfg.num_frames,
        hor_shape: cfg.hor_shape,
        ver_shape: cfg.ver_shape,
        max_people: args.max_people,
        fps: 15.0,
    };
    let [d, w] = cfg.hor_shape;
    let h = cfg.ver_shape[1];
    let (t, k) = (cfg.num_frames, cfg.num_joints);
    let mut sample_sha256 = Vec::with_capacity(args.count);
    for i in 0..args.count {
        let scene = spec.render(args.seed, i as u64, &calib);
        let joints: Vec<Vec<[f64; 3]>> = scene.joints.iter().map(|p| p.to_vec()).collect();
        let keypoints = match &calib.camera {
            Some(cam) => joints
                .iter()
                .map(|p| {
                    p.iter()
                        .map(|&j| match calib.to_image(j) {
                            Some([u, v])
                                if u >= 0.0
                                    && v >= 0.0
                                    && u < cam.width as f64
                                    && v < cam.height as f64 =>
                            {
                                [u, v, 1.0]
                            }
                            _ => [0.0, 0.0, 0.0],
                        })
                        .collect()
                })
                .collect(),
            None => Vec::new(),
        };
        let path = args.output.join(format!("{i:05}.npz"));
        write_sample(
            &path,
            (&scene.hor, [t, d, w]),
            (&scene.ver, [t, d, h]),
            &Labels {
                boxes: joints.iter().map(|p| box_of(p)).collect(),
                joints,
                keypoints,
                image_boxes: Vec::new(),
            },
            k,
        )?;
        sample_sha256.push(raptr::digest::file_sha256(&path)?);
    }
    let info = DatasetInfo {
        format: FORMAT.into(),
        samples: args.count,
        num_frames: t,
        hor_shape: cfg.hor_shape,
        ver_shape: cfg.ver_shape,
        joint_names: cfg.joint_names.clone(),
        calibration: calib,
        sample_sha256,
    };
    write_atomic(&args.output.join("dataset.json"), |out| {
        Ok(serde_json::to_writer_pretty(out, &info)?)
    })
    .map_err(Failure::bad_input)?;
    eprintln!(
        "raptr-infer: wrote {} samples to {}",
        args.count,
        args.output.display()
    );
    Ok(())
}

/// The 3D box label of a synthetic person: the box enclosing its joints.
fn box_of(joints: &[[f64; 3]]) -> raptr::data::Box3 {
    let (centre, size) = raptr::eval::enclosing_box(joints);
    raptr::data::Box3 { centre, size }
}

/// `i/n` -> (i, n), when `0 <= i < n`.
fn shard_parts(s: &str) -> Option<(usize, usize)> {
    let (i, n) = s.split_once('/')?;
    let (i, n) = (i.trim().parse().ok()?, n.trim().parse().ok()?);
    (i < n).then_some((i, n))
}

/// `--shard i/n` -> (i, n).
fn parse_shard(s: &str) -> Result<(usize, usize), Failure> {
    match shard_parts(s) {
        Some(parts) => Ok(parts),
        _ => Err(usage(format!(
            "--shard {s:?}: expected I/N with 0 <= I < N"
        ))),
    }
}

/// A saved sample's predictions, or the error it failed with.
type SavedOutcome = Result<Vec<Prediction>, SampleError>;

/// Saved predictions by sample key ([`sample_key`]), with the config of the model that made
/// them when the file's header has it.
struct SavedPredictions {
    config: Option<raptr::Config>,
    by_key: HashMap<String, SavedOutcome>,
    /// The SHA-256 of the input each prediction was made from, where the file says: a saved
    /// line's `sha256`, or the report header's entry for the sample's file.
    input_sha256: HashMap<String, String>,
    /// The dataset the header names (`eval --save-predictions` writes it).
    dataset: Option<DatasetIdentity>,
}

/// How saved predictions name a dataset sample: in raptr's layout its number (`NNNNN`, from
/// the file name, wherever the dataset lies); in MMVR's and HIBER's its path relative to the
/// dataset folder (`P1/d5s2/000/00383_radar.npz`).
fn sample_key(source: &Source, dir: &Path, name: &str) -> Option<String> {
    let path = Path::new(name);
    match source {
        Source::Raptr(_) => {
            let stem = path.file_stem()?.to_str()?;
            stem.parse::<usize>().ok().map(|i| format!("{i:05}"))
        }
        _ => Some(
            path.strip_prefix(dir)
                .unwrap_or(path)
                .to_string_lossy()
                .into_owned(),
        ),
    }
}

/// Reads saved predictions for the samples of `source` (in folder `dir`).
fn read_predictions(path: &Path, source: &Source, dir: &Path) -> Result<SavedPredictions, Failure> {
    let text = std::fs::read_to_string(path).map_err(|source| raptr::Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let fail = |m: String| usage(format!("--predictions {}: {m}", path.display()));
    let (header, samples) = report_samples(&text).map_err(fail)?;
    let config = match header.get("config") {
        Some(c) => Some(
            raptr::Config::from_json(&c.to_string())
                .map_err(|e| fail(format!("its header's {e}")))?,
        ),
        None => None,
    };
    let dataset = match header.get("dataset") {
        Some(d) => Some(
            serde_json::from_value::<DatasetIdentity>(d.clone())
                .map_err(|e| fail(format!("its header's dataset: {e}")))?,
        ),
        None => None,
    };
    // An inference report's header lists each input file with its SHA-256.
    let mut file_sha256 = HashMap::new();
    for input in header["inputs"].as_array().into_iter().flatten() {
        if let (Some(file), Some(sha)) = (input["file"].as_str(), input["sha256"].as_str()) {
            file_sha256.insert(file.to_string(), sha.to_string());
        }
    }
    let mut out = HashMap::new();
    let mut input_sha256 = HashMap::new();
    for s in &samples {
        let file = s["file"]
            .as_str()
            .ok_or_else(|| fail("a sample without `file`".into()))?;
        let index = sample_key(source, dir, file)
            .ok_or_else(|| fail(format!("{file}: not a dataset sample name (NNNNN.npz)")))?;
        if let Some(sha) = s["sha256"]
            .as_str()
            .or(file_sha256.get(file).map(String::as_str))
        {
            input_sha256.insert(index.clone(), sha.to_string());
        }
        if let Some(error) = s.get("error") {
            let error: SampleError = serde_json::from_value(error.clone())
                .map_err(|e| fail(format!("{file}: a malformed `error`: {e}")))?;
            out.insert(index, Err(error));
            continue;
        }
        let poses = s["poses"]
            .as_array()
            .ok_or_else(|| fail(format!("{file}: no `poses`")))?;
        let preds = poses
            .iter()
            .map(|p| {
                let joints = p["joints"].as_array().ok_or("no joints")?;
                // `n` numbers, or None.
                let vec = |v: &serde_json::Value, n: usize| -> Option<Vec<f64>> {
                    let numbers: Option<Vec<f64>> = v
                        .as_array()?
                        .iter()
                        .map(serde_json::Value::as_f64)
                        .collect();
                    numbers.filter(|x| x.len() == n)
                };
                let radar: Option<Vec<[f64; 3]>> = joints
                    .iter()
                    .map(|j| vec(&j["radar"], 3).map(|v| [v[0], v[1], v[2]]))
                    .collect();
                let pixels: Option<Vec<[f64; 2]>> = joints
                    .iter()
                    .map(|j| vec(&j["pixel"], 2).map(|v| [v[0], v[1]]))
                    .collect();
                Ok(Prediction {
                    joints: radar.ok_or("a joint without `radar`")?,
                    pixels,
                })
            })
            .collect::<Result<Vec<_>, &str>>()
            .map_err(|e| fail(format!("{file}: {e}")))?;
        out.insert(index, Ok(preds));
    }
    Ok(SavedPredictions {
        config,
        by_key: out,
        input_sha256,
        dataset,
    })
}

/// `eval`: batched inference (or saved predictions) over a dataset shard, then the metrics.
pub fn eval(args: EvalArgs) -> Result<(), Failure> {
    let batch_size = args.batch.batch_size()?;
    let inputs = [args.predictions.as_deref(), args.split.as_deref()];
    let inputs = [&inputs[..], &args.model.files()[..]].concat();
    for (flag, output) in [
        ("-o", &args.output),
        ("--save-predictions", &args.save_predictions),
    ] {
        let Some(output) = output else { continue };
        refuse_input_as_output(flag, output, &inputs)?;
        // The dataset's files are inputs too: its maps and labels (.npz, .npy), dataset.json.
        let real = |p: &Path| p.canonicalize().ok();
        if let (Some(out), Some(dataset)) = (real(output), real(&args.dataset)) {
            let read = out.file_name().is_some_and(|n| n == "dataset.json")
                || out.extension().is_some_and(|e| {
                    e.eq_ignore_ascii_case("npz") || e.eq_ignore_ascii_case("npy")
                });
            if read && out.starts_with(&dataset) {
                return Err(usage(format!(
                    "{flag} {} is a file of the dataset {}: writing it would destroy it",
                    output.display(),
                    args.dataset.display()
                )));
            }
        }
    }
    let source = Source::open(&args.dataset, args.split.as_deref())?;
    let (shard, shards) = args
        .shard
        .as_deref()
        .map(parse_shard)
        .transpose()?
        .unwrap_or((0, 1));
    let all_samples = source.samples();
    let identity = DatasetIdentity::of(&source, &all_samples, &args.dataset);
    let samples: Vec<SampleRef> = all_samples
        .into_iter()
        .enumerate()
        .filter(|(i, _)| i % shards == shard)
        .map(|(_, s)| s)
        .collect();
    let mut failed = Vec::new();
    let mut skip_or_fail = |name: &str, error: SampleError| -> Result<(), Failure> {
        if args.batch.skip_bad {
            eprintln!("raptr-infer: skipping {name}: {error}");
            failed.push(FailedSample {
                sample: name.into(),
                error,
            });
            Ok(())
        } else {
            Err(Failure::bad_input(anyhow::anyhow!("{name}: {error}")))
        }
    };
    let (weights, predictions) = match &args.predictions {
        Some(p) => (None, Some(read_predictions(p, &source, &args.dataset)?)),
        None => (Some(args.model.load()?), None),
    };
    // MMVR's and HIBER's labels are read with the config of the model that made the predictions.
    let saved_config = match (&predictions, &source) {
        (Some(saved), Source::Mmvr(_) | Source::Hiber(_)) => {
            Some(saved.config.clone().ok_or_else(|| {
                usage(format!(
                    "--predictions: its header has no model config, which reading {} labels needs \
                 (write the predictions with eval --save-predictions)",
                    source.layout()
                ))
            })?)
        }
        _ => None,
    };
    // The layout's own calibration unless --calib names one: raptr's layout records it in
    // dataset.json, MMVR and HIBER have bundled ones.
    let calib = match (&args.model.calib, &source) {
        (Some(path), _) => Calibration::load(path)?,
        (None, Source::Raptr(d)) => d.info.calibration.clone(),
        (None, _) => bundled_calibration(source.layout())?,
    };
    let weights = weights.map(|(estimator, options, info)| {
        (estimator.with_calibration(calib.clone()), options, info)
    });
    let joint_names = match (&weights, source.joint_names()) {
        (Some((estimator, _, _)), names) => {
            let cfg = estimator.model().config();
            let want = match (&source, names) {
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
                return Err(usage(format!(
                    "the model's {} joints do not match {want}",
                    cfg.num_joints
                )));
            }
            cfg.joint_names.clone()
        }
        (None, names) => match (names, &saved_config) {
            (Some(names), _) => names,
            (None, Some(cfg)) => cfg.joint_names.clone(),
            (None, None) => unreachable!("a config for MMVR and HIBER predictions"),
        },
    };
    if let Some(named) = predictions.as_ref().and_then(|p| p.dataset.as_ref()) {
        if *named != identity {
            return Err(usage(format!(
                "--predictions {}: its header names another dataset ({} samples of {} layout, \
                 names digest {}, content digest {}; this one has {} of {}, {}, {})",
                args.predictions
                    .as_deref()
                    .unwrap_or(Path::new(""))
                    .display(),
                named.samples,
                named.layout,
                &named.sha256[..12],
                named.content_sha256.as_deref().unwrap_or("none"),
                identity.samples,
                identity.layout,
                &identity.sha256[..12],
                identity.content_sha256.as_deref().unwrap_or("none"),
            )));
        }
    }
    // Frames a sample stacks, which sets the files it reads.
    let frames = match (&weights, &saved_config, &source) {
        (Some((estimator, _, _)), _, _) => estimator.model().config().num_frames,
        (None, Some(cfg), _) => cfg.num_frames,
        (None, None, Source::Raptr(d)) => d.info.num_frames,
        (None, None, _) => unreachable!("a config for MMVR and HIBER predictions"),
    };
    // The digest of what this shard read: each sample's key and SHA-256, one a line.
    let mut content = Sha256::new();
    let mut report = EvalReport::new(joint_names);
    let progress = progress_bar(samples.len(), args.model.quiet, "samples");
    // With --save-predictions, each sample's entry: its key, the SHA-256 of its input (when it
    // could be read), and its poses or error.
    let save = |sink: &mut Option<&mut dyn Write>,
                name: &str,
                sha256: Option<&str>,
                outcome: std::result::Result<&[raptr::Pose], &SampleError>|
     -> Result<(), Failure> {
        let Some(out) = sink.as_mut() else {
            return Ok(());
        };
        let file = sample_key(&source, &args.dataset, name).unwrap_or_else(|| name.into());
        let mut entry = match outcome {
            Ok(poses) => serde_json::json!({"file": file, "index": 0, "poses": poses}),
            Err(e) => serde_json::json!({"file": file, "index": 0, "error": e}),
        };
        if let Some(sha256) = sha256 {
            entry["sha256"] = sha256.into();
        }
        writeln!(out, "{entry}").map_err(|e| {
            let shown = match args.save_predictions.as_deref() {
                Some(p) if p != Path::new("-") => p.display().to_string(),
                _ => "standard output".into(),
            };
            Failure::bad_input(anyhow::Error::new(e).context(format!("writing {shown}")))
        })
    };
    let mut run = |mut sink: Option<&mut dyn Write>| -> Result<(), Failure> {
        for chunk in samples.chunks(batch_size) {
            match (&weights, &predictions) {
                (_, Some(saved)) => {
                    for s in chunk {
                        let key = sample_key(&source, &args.dataset, &s.name).unwrap_or_default();
                        let predicted_from = saved.input_sha256.get(&key);
                        let saved = saved.by_key.get(&key).ok_or_else(|| {
                            usage(format!("--predictions has no entry for {} ({key})", s.name))
                        })?;
                        let labels = match (&source, &saved_config) {
                            (Source::Raptr(d), _) => d.labels(s.position()),
                            (_, Some(cfg)) => source.load(s, cfg, &calib).map(|(_, labels)| labels),
                            (_, None) => unreachable!("a config for MMVR and HIBER predictions"),
                        };
                        // Its files' digest once they are known to be there.
                        let read = labels.and_then(|l| Ok((l, source.sample_sha256(s, frames)?)));
                        let (labels, sha256) = match read {
                            Ok(read) => read,
                            Err(e) => {
                                skip_or_fail(&s.name, unreadable(e))?;
                                continue;
                            }
                        };
                        if predicted_from.is_some_and(|p| *p != sha256) {
                            return Err(usage(format!(
                                "--predictions: {} was predicted from an input of SHA-256 {}, \
                                 the dataset's sample has {sha256}: predictions of another \
                                 dataset",
                                s.name,
                                predicted_from.expect("some")
                            )));
                        }
                        content.update(format!("{key}\t{sha256}\n"));
                        match saved {
                            Ok(preds) => {
                                report.add_frame(preds, &labels);
                                report.add_calibration_check(&labels, &calib);
                            }
                            Err(e) => skip_or_fail(&s.name, e.clone())?,
                        }
                    }
                }
                (Some((estimator, options, _)), None) => {
                    let cfg = estimator.model().config();
                    // Samples of one recording day share a forward pass (they share the preprocessing).
                    let mut loaded: Vec<(Option<u32>, Heatmaps, Labels, &str, String)> = Vec::new();
                    for s in chunk {
                        // Its files' digest once they are known to be there.
                        let read = source.load(s, cfg, &calib).and_then(|(maps, labels)| {
                            Ok((maps, labels, source.sample_sha256(s, frames)?))
                        });
                        match read {
                            Ok((maps, labels, sha256)) => {
                                let key = sample_key(&source, &args.dataset, &s.name);
                                content.update(format!("{}\t{sha256}\n", key.unwrap_or_default()));
                                loaded.push((s.day, maps, labels, &s.name, sha256))
                            }
                            Err(e) => {
                                let error = unreadable(e);
                                save(&mut sink, &s.name, None, Err(&error))?;
                                skip_or_fail(&s.name, error)?
                            }
                        }
                    }
                    let mut start = 0;
                    while start < loaded.len() {
                        let day = loaded[start].0;
                        let end = start + loaded[start..].iter().take_while(|l| l.0 == day).count();
                        let group = &loaded[start..end];
                        let hor = concatenate(
                            Axis(0),
                            &group.iter().map(|g| g.1.hor.view()).collect::<Vec<_>>(),
                        )
                        .map_err(Failure::bad_input)?;
                        let ver = concatenate(
                            Axis(0),
                            &group.iter().map(|g| g.1.ver.view()).collect::<Vec<_>>(),
                        )
                        .map_err(Failure::bad_input)?;
                        // --preprocess replaces the model's preprocessing, per-day statistics too.
                        let preprocess = match args.model.preprocess {
                            Some(_) => estimator.preprocess(),
                            None => cfg.preprocess_for_day(day)?,
                        };
                        let outcomes = estimator.infer_with(&hor, &ver, preprocess, options)?;
                        for ((_, _, labels, name, sha256), outcome) in group.iter().zip(outcomes) {
                            let poses = match outcome {
                                Ok(poses) => poses,
                                Err(e) => {
                                    save(&mut sink, name, Some(sha256), Err(&e))?;
                                    skip_or_fail(name, e)?;
                                    continue;
                                }
                            };
                            save(&mut sink, name, Some(sha256), Ok(&poses))?;
                            let preds: Vec<Prediction> = poses
                                .into_iter()
                                .map(|p| Prediction {
                                    joints: p.joints.iter().map(|j| j.radar).collect(),
                                    pixels: p.joints.iter().map(|j| j.pixel).collect(),
                                })
                                .collect();
                            report.add_frame(&preds, labels);
                            report.add_calibration_check(labels, &calib);
                        }
                        start = end;
                    }
                }
                (None, None) => unreachable!("a model or predictions"),
            }
            progress.inc(chunk.len() as u64);
        }
        Ok(())
    };
    match (&args.save_predictions, &weights) {
        (Some(path), Some((estimator, _, info))) => {
            let header = serde_json::json!({"header": {
                "raptr_version": env!("CARGO_PKG_VERSION"),
                "dataset": identity,
                "weights": info,
                "config": estimator.model().config(),
                "calibration": calib,
            }});
            let mut outcome = Ok(());
            let written = write_atomic(path, |out| {
                writeln!(out, "{header}")?;
                outcome = run(Some(out));
                match &outcome {
                    Ok(()) => Ok(()),
                    Err(f) => Err(anyhow::anyhow!("stopped: {}", f.error)),
                }
            });
            outcome?;
            written.map_err(Failure::bad_input)?;
        }
        _ => run(None)?,
    }
    progress.finish_and_clear();
    let model_options = weights.as_ref().map(|w| w.1.clone());
    let model_options = model_options.as_ref();
    let preprocess_override = match (&weights, &args.model.preprocess) {
        (Some((estimator, _, _)), Some(_)) => Some(estimator.preprocess().clone()),
        _ => None,
    };
    let out = EvalOutput {
        dataset: args.dataset.display().to_string(),
        identity,
        weights: weights.map(|w| w.2),
        predictions: args.predictions.map(|p| p.display().to_string()),
        settings: EvalSettings {
            threshold: model_options.map(|o| o.threshold),
            max_people: model_options.and_then(|o| o.max_people),
            max_non_finite: model_options.map(|o| o.max_non_finite),
            calibration: calib,
            preprocess: preprocess_override,
            split_sha256: args.split.as_deref().map(file_sha256).transpose()?,
        },
        shards: vec![format!("{shard}/{shards}")],
        content_sha256: vec![hex(&content.finalize())],
        failed,
        report,
    };
    // The table and the report first: plots that cannot be drawn never lose them.
    let predictions_to_stdout = args.save_predictions.as_deref() == Some(Path::new("-"));
    finish(&out, args.output.as_deref(), predictions_to_stdout)?;
    #[cfg(feature = "render")]
    if let Some(dir) = &args.plots {
        write_plots(&out.report, dir)?;
    }
    Ok(())
}

/// Writes the evaluation's plots into `dir` (created), each file atomically.
#[cfg(feature = "render")]
fn write_plots(report: &EvalReport, dir: &Path) -> Result<(), Failure> {
    let plots = raptr::render::plots::eval_plots(report)?;
    std::fs::create_dir_all(dir).map_err(|source| raptr::Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    for (name, bytes) in plots.files {
        write_atomic(&dir.join(name), |w| Ok(w.write_all(&bytes)?)).map_err(Failure::bad_input)?;
    }
    for (plot, why) in plots.left_out {
        eprintln!("raptr-infer: --plots: {plot} left out: {why}");
    }
    Ok(())
}

/// Prints the table and writes the JSON report when asked. The table goes to standard output,
/// or to standard error when `stdout_taken` (a machine-readable output is there: `-o -`,
/// `--save-predictions -`), so that what a program reads stays one document.
fn finish(out: &EvalOutput, path: Option<&Path>, stdout_taken: bool) -> Result<(), Failure> {
    if let Some(path) = path {
        write_atomic(path, |w| Ok(serde_json::to_writer_pretty(w, out)?))
            .map_err(Failure::bad_input)?;
    }
    let (covered, of) = shard_coverage(&out.shards).map_err(usage)?;
    let stdout = Path::new("-");
    let to_stderr = stdout_taken || path == Some(stdout);
    let print = |w: &mut dyn Write| -> anyhow::Result<()> {
        if covered < of {
            writeln!(w, "**partial: {covered} of {of} shards**\n")?;
        }
        write!(w, "{}", out.report.markdown())?;
        if !out.failed.is_empty() {
            writeln!(
                w,
                "\n{} failed and were left out (listed with their errors in the JSON report)",
                crate::args::count(out.failed.len(), "sample")
            )?;
        }
        Ok(())
    };
    if to_stderr {
        print(&mut std::io::stderr().lock()).map_err(Failure::bad_input)
    } else {
        write_atomic(stdout, print).map_err(Failure::bad_input)
    }
}

/// How many shards the list covers, and of how many; an error for mixed shard counts.
fn shard_coverage(shards: &[String]) -> Result<(usize, usize), String> {
    let mut of = None;
    for shard in shards {
        let (_, n) = shard_parts(shard).ok_or_else(|| format!("shard {shard:?} is not I/N"))?;
        match of {
            Some(m) if m != n => {
                return Err(format!(
                    "shards of {m} and of {n} parts cannot be merged (a whole report is shard 0/1)"
                ))
            }
            _ => of = Some(n),
        }
    }
    Ok((shards.len(), of.unwrap_or(1)))
}

/// `eval-merge`: sums the shard reports.
pub fn merge(args: MergeArgs) -> Result<(), Failure> {
    if let Some(output) = &args.output {
        let reports: Vec<Option<&Path>> = args.reports.iter().map(|p| Some(p.as_path())).collect();
        refuse_input_as_output("-o", output, &reports)?;
    }
    let mut merged: Option<EvalOutput> = None;
    for path in &args.reports {
        let text = std::fs::read_to_string(path).map_err(|source| raptr::Error::Io {
            path: path.clone(),
            source,
        })?;
        let part: EvalOutput = serde_json::from_str(&text)
            .map_err(|e| usage(format!("{}: not an eval report: {e}", path.display())))?;
        match &mut merged {
            None => merged = Some(part),
            Some(m) => {
                if m.identity != part.identity {
                    return Err(usage(format!(
                        "{}: another dataset ({} samples of {} layout, digest {}; the first \
                         report has {} of {}, digest {})",
                        path.display(),
                        part.identity.samples,
                        part.identity.layout,
                        &part.identity.sha256[..12],
                        m.identity.samples,
                        m.identity.layout,
                        &m.identity.sha256[..12]
                    )));
                }
                if m.weights != part.weights || m.predictions != part.predictions {
                    return Err(usage(format!(
                        "{}: another model or predictions",
                        path.display()
                    )));
                }
                if let Some(difference) = m.settings.difference(&part.settings) {
                    return Err(usage(format!(
                        "{}: run with other settings: {difference}",
                        path.display()
                    )));
                }
                if let Some(dup) = part.shards.iter().find(|s| m.shards.contains(s)) {
                    return Err(usage(format!(
                        "{}: shard {dup} is already merged",
                        path.display()
                    )));
                }
                m.report
                    .merge(&part.report)
                    .map_err(|e| usage(format!("{}: {e}", path.display())))?;
                m.shards.extend(part.shards);
                m.content_sha256.extend(part.content_sha256);
                m.failed.extend(part.failed);
                shard_coverage(&m.shards).map_err(|e| usage(format!("{}: {e}", path.display())))?;
            }
        }
    }
    let merged = merged.expect("clap requires at least one report");
    let (covered, of) = shard_coverage(&merged.shards).map_err(usage)?;
    if covered < of && !args.partial {
        return Err(usage(format!(
            "{covered} of {of} shards given ({}): pass --partial to merge an incomplete set",
            merged.shards.join(", ")
        )));
    }
    finish(&merged, args.output.as_deref(), false)
}
