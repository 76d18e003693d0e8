//! `raptr-infer`: radar heatmaps in, 3D poses out. A thin shell over the raptr library.

mod args;
mod evaluate;
mod inspect;
mod output;
#[cfg(feature = "radar")]
mod radar;
#[cfg(feature = "render")]
mod render;
mod stream;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use args::{Cli, Command, Settings};
use output::ReportWriter;
use raptr::input::HeatmapReader;
use raptr::{SampleError, SampleErrorKind};

/// Exit code for bad usage or bad input (clap uses it for usage errors too).
const EXIT_BAD_INPUT: u8 = 2;
/// Exit code for an internal error.
const EXIT_INTERNAL: u8 = 1;

/// An error with the exit code it maps to.
pub(crate) struct Failure {
    code: u8,
    error: anyhow::Error,
}

impl Failure {
    /// Bad usage or bad input (exit 2) with this error.
    pub(crate) fn bad_input(error: impl Into<anyhow::Error>) -> Self {
        Failure {
            code: EXIT_BAD_INPUT,
            error: error.into(),
        }
    }
}

impl From<raptr::Error> for Failure {
    fn from(e: raptr::Error) -> Self {
        let code = match e {
            raptr::Error::Tensor(_) => EXIT_INTERNAL,
            _ => EXIT_BAD_INPUT,
        };
        Failure {
            code,
            error: e.into(),
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let outcome = output::remove_temporary_files_on_signals()
        .map_err(Failure::bad_input)
        .and_then(|()| run(cli));
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        // The reader of standard output went away (`| head`): a quiet end, whichever
        // subcommand wrote.
        Err(f) if output::is_broken_pipe(&f.error) => ExitCode::SUCCESS,
        Err(f) => {
            eprintln!("raptr-infer: error: {}", message(&f.error));
            ExitCode::from(f.code)
        }
    }
}

/// An error and its causes on one line, each cause once (an error whose message already
/// quotes its cause, as raptr's I/O errors do, does not get it twice).
fn message(error: &anyhow::Error) -> String {
    let mut text = error.to_string();
    for cause in error.chain().skip(1) {
        let cause = cause.to_string();
        if !text.contains(&cause) {
            text = format!("{text}: {cause}");
        }
    }
    text
}

/// A progress bar on stderr, hidden when `quiet` or when stderr is not a terminal.
pub(crate) fn progress_bar(total: usize, quiet: bool, what: &str) -> ProgressBar {
    let progress = if quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(total as u64)
    };
    let template = format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}} eta {{eta}}");
    progress.set_style(ProgressStyle::with_template(&template).expect("a valid template"));
    progress
}

fn run(cli: Cli) -> Result<(), Failure> {
    match cli.command {
        Some(Command::Synth(args)) => evaluate::synth(args),
        Some(Command::Eval(args)) => evaluate::eval(args),
        Some(Command::EvalMerge(args)) => evaluate::merge(args),
        Some(Command::Stream(args)) => stream::stream(args),
        Some(Command::Inspect(args)) => inspect::inspect(args),
        #[cfg(feature = "radar")]
        Some(Command::Heatmaps(args)) => radar::heatmaps(args),
        #[cfg(feature = "radar")]
        Some(Command::SimulateRaw(args)) => radar::simulate_raw(args),
        #[cfg(feature = "render")]
        Some(Command::Render(args)) => render::render(args),
        None => infer(Settings::resolve(cli.infer)?),
    }
}

fn infer(settings: Settings) -> Result<(), Failure> {
    let header = output::Header::new(&settings);
    let mut failed = 0;
    output::write_atomic(&settings.output, |out| {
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
            args::count(failed, "sample")
        );
    }
    Ok(())
}

/// Runs every input file batch by batch (memory follows the batch, not the file) and writes
/// each sample's poses as they come. A failed sample, or a file that cannot be read (from the
/// sample where reading stopped), stops the run, or with --skip-bad is written with its error.
fn infer_into(settings: &Settings, report: &mut ReportWriter) -> anyhow::Result<()> {
    let estimator = &settings.estimator;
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
            for outcome in estimator.infer(&batch.hor, &batch.ver, &settings.options)? {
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
