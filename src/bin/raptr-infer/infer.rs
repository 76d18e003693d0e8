//! The main command: inference on heatmap files, written as a report.

use std::path::{Path, PathBuf};

use raptr::input::HeatmapReader;
use raptr::report::{InputInfo, ReportHeader, WeightsInfo};
use raptr::{Estimator, InferOptions, SampleError, SampleErrorKind, Workspace};

use crate::args::{Format, InferArgs};
use crate::failure::{Failure, EXIT_BAD_INPUT, EXIT_INTERNAL};
use crate::report_writer::ReportWriter;
use crate::terminal::{count, progress_bar};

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
                Err(e) => return Err(e.into()),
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

pub fn infer(settings: Settings) -> Result<(), Failure> {
    let header = ReportHeader::new(
        &settings.estimator,
        &settings.options,
        settings.weights.clone(),
        settings.input_infos.clone(),
    );
    let mut failed = 0;
    crate::output::write_atomic(&settings.output, |out| {
        let mut report = ReportWriter::start(out, settings.format, &header)?;
        infer_into(&settings, &mut report)?;
        failed = report.finish()?;
        Ok(())
    })
    .map_err(|error| {
        let internal = matches!(error.downcast_ref(), Some(raptr::Error::Tensor(_)));
        Failure {
            code: if internal {
                EXIT_INTERNAL
            } else {
                EXIT_BAD_INPUT
            },
            error,
        }
    })?;
    if failed > 0 {
        eprintln!(
            "raptr-infer: {} failed; the report gives each one's error",
            count(failed, "sample")
        );
    }
    Ok(())
}

/// Runs every input file batch by batch (memory follows the batch, not the file) and writes
/// each sample's poses as they come. A failed sample, or a file that cannot be read (from the
/// sample where reading stopped), stops the run, or with --skip-bad is written with its error.
fn infer_into(settings: &Settings, report: &mut ReportWriter) -> anyhow::Result<()> {
    let estimator = &settings.estimator;
    // The model's scratch memory, kept from one batch to the next.
    let mut workspace = Workspace::default();
    let progress = progress_bar(settings.inputs.len(), settings.quiet, "files");
    for path in &settings.inputs {
        let file = path.display().to_string();
        let mut index = 0;
        let mut reader = match HeatmapReader::open(path, estimator.model().config()) {
            Ok(reader) => Some(reader),
            Err(e) => {
                unreadable(settings, report, &file, index, e)?;
                None
            }
        };
        while let Some(r) = reader.as_mut() {
            let batch = match r.next_batch(settings.batch_size) {
                Ok(Some(batch)) => batch,
                Ok(None) => break,
                Err(e) => {
                    unreadable(settings, report, &file, index, e)?;
                    break;
                }
            };
            let preprocess = estimator.preprocess();
            let outcomes = estimator.infer_in(
                &batch.hor,
                &batch.ver,
                preprocess,
                &settings.options,
                &mut workspace,
            )?;
            for outcome in outcomes {
                if let Err(e) = &outcome {
                    anyhow::ensure!(settings.skip_bad, "{file} sample {index}: {e}");
                }
                report.sample(&file, index, &outcome)?;
                index += 1;
            }
        }
        progress.inc(1);
    }
    progress.finish_and_clear();
    Ok(())
}

/// A file that cannot be read from sample `index` on: the run's error, or with --skip-bad an
/// entry with an `unreadable` error (the rule `eval --skip-bad` follows for a dataset sample).
fn unreadable(
    settings: &Settings,
    report: &mut ReportWriter,
    file: &str,
    index: usize,
    error: raptr::Error,
) -> anyhow::Result<()> {
    if !settings.skip_bad {
        return Err(error.into());
    }
    let error = SampleError::new(SampleErrorKind::Unreadable, error.to_string());
    report.sample(file, index, &Err(error))
}
