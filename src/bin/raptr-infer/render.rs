//! `render`: a picture of one input sample with its poses (and labels).

use std::path::Path;

use ndarray::s;
use raptr::coords::Calibration;
use raptr::dataset::Labels;
use raptr::input::HeatmapReader;
use raptr::render::{render_png, render_svg, Person, Scene};
use raptr::{Config, SampleError};
use serde::Deserialize;

use raptr::report::{InputInfo, SampleEntry};

use crate::args::RenderArgs;
use crate::failure::usage;
use crate::failure::Failure;
use crate::load::{load_calibration, load_weights};
use crate::output::{refuse_input_as_output, write_atomic};

/// Refuse poses files larger than this (they are read whole).
const MAX_REPORT_BYTES: u64 = 1 << 30;

/// The parts of a report's header a figure needs.
#[derive(Debug, Deserialize)]
struct Head {
    inputs: Option<Vec<InputInfo>>,
    config: Config,
    calibration: Calibration,
}

/// A pose as a figure draws it.
#[derive(Debug, Deserialize)]
struct PoseEntry {
    score: f32,
    joints: Vec<JointEntry>,
}

#[derive(Debug, Deserialize)]
struct JointEntry {
    radar: [f64; 3],
}

/// Reads a JSON or JSON-lines report: its header and sample entries.
fn read_report(path: &Path) -> Result<(Head, Vec<SampleEntry<PoseEntry>>), Failure> {
    let io = |source| raptr::Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let size = std::fs::metadata(path).map_err(io)?.len();
    if size > MAX_REPORT_BYTES {
        return Err(usage(format!(
            "--poses {}: {size} bytes, more than the {MAX_REPORT_BYTES} a report may have",
            path.display()
        )));
    }
    let text = std::fs::read_to_string(path).map_err(io)?;
    let read = raptr::report::read_report(&text).map_err(|e| {
        usage(format!(
            "--poses {}: not a raptr-infer report (--format json or jsonl): {e}",
            path.display()
        ))
    })?;
    Ok((read.header, read.samples))
}

pub fn render(args: RenderArgs) -> Result<(), Failure> {
    let inputs = [
        Some(args.input.as_path()),
        args.poses.as_deref(),
        args.labels.as_deref(),
    ];
    let optional = [args.weights.as_deref(), args.calib.as_deref()];
    refuse_input_as_output("-o", &args.output, &[&inputs[..], &optional[..]].concat())?;
    let ext = args
        .output
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let svg = match ext.as_deref() {
        Some("png") => false,
        Some("svg") => true,
        _ => {
            return Err(usage(format!(
                "-o {}: the figure's name must end in .png or .svg",
                args.output.display()
            )))
        }
    };
    let file = args.input.display().to_string();
    let (config, calibration, outcome) = match &args.poses {
        Some(poses) => {
            let (config, calibration, outcome) = poses_of(&args, poses)?;
            (config, calibration, Some(outcome))
        }
        None => {
            let (weights, _) = load_weights(args.weights.as_deref(), None)?;
            (
                weights.config,
                load_calibration(args.calib.as_deref())?,
                None,
            )
        }
    };
    let mut reader = HeatmapReader::open(&args.input, &config)?;
    check_sample(args.sample, &file, reader.len())?;
    let mut skipped = 0;
    let maps = loop {
        let batch = reader
            .next_batch(1)?
            .expect("the file holds more than --sample samples");
        if skipped == args.sample {
            break batch;
        }
        skipped += 1;
    };
    let predicted: Vec<Person> = match &outcome {
        Some(Ok(poses)) => poses
            .iter()
            .map(|p| Person {
                joints: p.joints.iter().map(|j| j.radar).collect(),
                score: p.score,
            })
            .collect(),
        _ => Vec::new(),
    };
    let labels = read_labels(&args, &config, &calibration)?;
    let last = config.num_frames - 1;
    let labelled = labels
        .as_ref()
        .map(|l| format!(", {} labelled (white)", l.joints.len().max(l.boxes.len())))
        .unwrap_or_default();
    let title = match &outcome {
        Some(Err(e)) => format!("{file} sample {}: failed ({e})", args.sample),
        Some(Ok(_)) => format!(
            "{file} sample {}: {} predicted{labelled}",
            args.sample,
            predicted.len()
        ),
        None => format!("{file} sample {}: input alone{labelled}", args.sample),
    };
    let scene = Scene {
        hor: maps.hor.slice(s![0, last, .., ..]),
        ver: maps.ver.slice(s![0, last, .., ..]),
        calibration: &calibration,
        predicted: &predicted,
        labels: labels.as_ref(),
        title,
    };
    let bytes = if svg {
        render_svg(&scene)?.0.into_bytes()
    } else {
        render_png(&scene)?.0
    };
    write_atomic(&args.output, |out| Ok(out.write_all(&bytes)?)).map_err(Failure::bad_input)?;
    Ok(())
}

/// Refuses a `--sample` beyond the `samples` of `file`.
fn check_sample(sample: usize, file: &str, samples: usize) -> Result<(), Failure> {
    if sample < samples {
        return Ok(());
    }
    Err(usage(format!(
        "--sample {sample}: {file} has {samples} samples (0 to {})",
        samples.saturating_sub(1)
    )))
}

/// A sample's poses, or the error the report gives it.
type Outcome = Result<Vec<PoseEntry>, SampleError>;

/// What a poses report says of INPUT's sample: the config and calibration of its header, and
/// the sample's poses or error. Refused when the report holds the poses of other inputs.
fn poses_of(args: &RenderArgs, poses: &Path) -> Result<(Config, Calibration, Outcome), Failure> {
    let (head, entries) = read_report(poses)?;
    let poses_name = poses.display();
    let header_fault = |e: raptr::Error| usage(format!("--poses {poses_name}: its header's {e}"));
    let (config, calibration) = (head.config, head.calibration);
    config.validate().map_err(header_fault)?;
    calibration.validate().map_err(header_fault)?;
    let inputs = head.inputs.ok_or_else(|| {
        usage(format!(
            "--poses {poses_name}: its header lists no inputs (written by an older raptr-infer?): \
             it cannot be checked against {}",
            args.input.display()
        ))
    })?;
    let sha = raptr::digest::file_sha256(&args.input)?;
    let info = inputs.iter().find(|i| i.sha256 == sha).ok_or_else(|| {
        let listed: Vec<String> = inputs.iter().map(|i| i.file.clone()).collect();
        usage(format!(
            "--poses {poses_name} holds the poses of other inputs ({}), not of {} (SHA-256 {sha})",
            listed.join(", "),
            args.input.display()
        ))
    })?;
    check_sample(args.sample, &args.input.display().to_string(), info.samples)?;
    let entry = entries
        .into_iter()
        .find(|e| e.file == info.file && e.index == args.sample)
        .ok_or_else(|| {
            usage(format!(
                "--poses {poses_name} has no entry for sample {} of {}",
                args.sample, info.file
            ))
        })?;
    let outcome = match entry.error {
        Some(e) => Err(e),
        None => Ok(entry.poses.unwrap_or_default()),
    };
    Ok((config, calibration, outcome))
}

/// The labels of `--labels`, or INPUT's own when it holds raptr's label arrays.
fn read_labels(
    args: &RenderArgs,
    config: &Config,
    calibration: &Calibration,
) -> Result<Option<Labels>, Failure> {
    let k = config.num_joints;
    let Some(path) = &args.labels else {
        let has_joints = raptr::npy::NpzFile::open(&args.input).is_ok_and(|npz| npz.has("joints"));
        return Ok(if has_joints {
            Some(raptr::dataset::read_labels(&args.input, k)?)
        } else {
            None
        });
    };
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default();
    if let Some(frame) = name
        .strip_suffix("_radar.npz")
        .and_then(|f| f.parse::<u32>().ok())
    {
        let dir = path.parent().unwrap_or(Path::new("."));
        let segment = raptr::data::MmvrSegment::open(dir)?;
        let frame = segment.frame(frame)?;
        return Ok(Some(raptr::dataset::mmvr_labels(
            &frame,
            config,
            calibration,
        )));
    }
    Ok(Some(raptr::dataset::read_labels(path, k)?))
}
