//! The dataset commands: `synth`, `eval` and `eval-merge`.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use raptr::dataset::{write_synthetic, SynthOptions};
use raptr::eval::{
    evaluate, EvalDataset, EvalOptions, EvalReport, PredictionSink, Predictor, Progress,
    SavedPredictions, Shard,
};
use raptr::Calibration;

use crate::args::{EvalArgs, MergeArgs, SynthArgs};
use crate::failure::Failure;
use crate::failure::{option_flag, usage};
use crate::load::{load_calibration, load_weights};
use crate::output::{refuse_input_as_output, write_atomic};
use crate::terminal::progress_bar;

/// `synth`: renders labelled scenes into raptr's dataset layout (the library's
/// [`write_synthetic`]).
pub fn synth(args: SynthArgs) -> Result<(), Failure> {
    let (weights, _) = load_weights(args.weights.as_deref(), None)?;
    let calib = load_calibration(args.calib.as_deref())?;
    let options = SynthOptions {
        count: args.count,
        seed: args.seed,
        max_people: args.max_people,
    };
    write_synthetic(&args.output, &options, &weights.config, &calib).map_err(option_flag)?;
    eprintln!(
        "raptr-infer: wrote {} samples to {}",
        args.count,
        args.output.display()
    );
    Ok(())
}

/// `eval`: the library's evaluation of a model (or saved predictions) over a dataset shard,
/// then the table and the report.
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
    let dataset = EvalDataset::open(&args.dataset, args.split.as_deref())?;
    let shard = match args.shard.as_deref() {
        Some(s) => s.parse::<Shard>().map_err(option_flag)?,
        None => Shard::WHOLE,
    };
    let model;
    let predictor = match &args.predictions {
        Some(p) => Predictor::Saved(Box::new(SavedPredictions::read(p, &dataset)?)),
        None => {
            model = args.model.load()?;
            Predictor::Model {
                estimator: &model.0,
                options: &model.1,
                weights: model.2.clone(),
            }
        }
    };
    let calibration = args
        .model
        .calib
        .as_deref()
        .map(Calibration::load)
        .transpose()?;
    // --preprocess replaces the model's preprocessing, per-day statistics too.
    let preprocess = match (&predictor, &args.model.preprocess) {
        (Predictor::Model { estimator, .. }, Some(_)) => Some(estimator.preprocess().clone()),
        _ => None,
    };
    let bar = progress_bar(dataset.shard(shard).len(), args.model.quiet, "samples");
    let mut on_progress = |p: Progress| {
        for f in p.failed {
            bar.suspend(|| eprintln!("raptr-infer: skipping {}: {}", f.sample, f.error));
        }
        bar.set_position(p.done as u64);
        ControlFlow::Continue(())
    };
    let options = EvalOptions {
        shard,
        batch_size,
        skip_bad: args.batch.skip_bad,
        calibration,
        preprocess,
    };
    let report = match &args.save_predictions {
        Some(path) => {
            let name = match path.to_str() {
                Some("-") => PathBuf::from("standard output"),
                _ => path.clone(),
            };
            let mut outcome = None;
            let written = write_atomic(path, |out| {
                let sink = PredictionSink {
                    out,
                    name: name.clone(),
                };
                let run = evaluate(
                    &dataset,
                    &predictor,
                    &options,
                    Some(sink),
                    Some(&mut on_progress),
                );
                let stopped = run.as_ref().err().map(|e| anyhow::anyhow!("stopped: {e}"));
                outcome = Some(run);
                stopped.map_or(Ok(()), Err)
            });
            // The output could not even be opened: the evaluation never ran.
            let Some(outcome) = outcome else {
                return Err(Failure::bad_input(
                    written.expect_err("the evaluation ran unless the output failed"),
                ));
            };
            let report = outcome.map_err(|e| match e {
                // Saving failed: the run's error is the output's.
                raptr::Error::Io { ref path, .. } if *path == name => Failure::bad_input(
                    anyhow::Error::new(e).context(format!("writing {}", name.display())),
                ),
                e => e.into(),
            })?;
            written.map_err(Failure::bad_input)?;
            report
        }
        None => evaluate(&dataset, &predictor, &options, None, Some(&mut on_progress))?,
    };
    bar.finish_and_clear();
    // The table and the report first: plots that cannot be drawn never lose them.
    let predictions_to_stdout = args.save_predictions.as_deref() == Some(Path::new("-"));
    finish(&report, args.output.as_deref(), predictions_to_stdout)?;
    #[cfg(feature = "render")]
    if let Some(dir) = &args.plots {
        write_plots(&report.report, dir)?;
    }
    Ok(())
}

/// Writes the evaluation's plots into `dir` (created), each file atomically.
#[cfg(feature = "render")]
fn write_plots(report: &raptr::eval::Metrics, dir: &Path) -> Result<(), Failure> {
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
fn finish(out: &EvalReport, path: Option<&Path>, stdout_taken: bool) -> Result<(), Failure> {
    let table = out.table().map_err(|e| usage(e.to_string()))?;
    if let Some(path) = path {
        write_atomic(path, |w| Ok(serde_json::to_writer_pretty(w, out)?))
            .map_err(Failure::bad_input)?;
    }
    let stdout = Path::new("-");
    if stdout_taken || path == Some(stdout) {
        eprint!("{table}");
        Ok(())
    } else {
        write_atomic(stdout, |w| Ok(w.write_all(table.as_bytes())?)).map_err(Failure::bad_input)
    }
}

/// `eval-merge`: sums the shard reports.
pub fn merge(args: MergeArgs) -> Result<(), Failure> {
    if let Some(output) = &args.output {
        let reports: Vec<Option<&Path>> = args.reports.iter().map(|p| Some(p.as_path())).collect();
        refuse_input_as_output("-o", output, &reports)?;
    }
    let mut parts = Vec::new();
    for path in &args.reports {
        let text = std::fs::read_to_string(path).map_err(|source| raptr::Error::Io {
            path: path.clone(),
            source,
        })?;
        let part: EvalReport = serde_json::from_str(&text)
            .map_err(|e| usage(format!("{}: not an eval report: {e}", path.display())))?;
        parts.push((path.display().to_string(), part));
    }
    let merged = EvalReport::merge(parts, args.partial)?;
    finish(&merged, args.output.as_deref(), false)
}
