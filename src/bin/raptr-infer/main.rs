//! `raptr-infer`: radar heatmaps in, 3D poses out. A thin shell over the raptr library.

mod args;
mod evaluate;
mod output;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use args::{Cli, Command, Settings};
use output::{Report, SampleResult};

/// Exit code for bad usage or bad input (clap uses it for usage errors too).
const EXIT_BAD_INPUT: u8 = 2;
/// Exit code for an internal error.
const EXIT_INTERNAL: u8 = 1;

/// An error with the exit code it maps to.
pub(crate) struct Failure {
    code: u8,
    error: anyhow::Error,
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
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            eprintln!("raptr-infer: error: {:#}", f.error);
            ExitCode::from(f.code)
        }
    }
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
        None => infer(Settings::resolve(cli.infer)?),
    }
}

fn infer(settings: Settings) -> Result<(), Failure> {
    let estimator = &settings.estimator;
    let progress = progress_bar(settings.inputs.len(), settings.quiet, "files");
    let mut samples = Vec::new();
    for path in &settings.inputs {
        let maps = raptr::input::read_npz(path, estimator.model().config())?;
        let mut start = 0;
        while start < maps.len() {
            let end = (start + settings.batch_size).min(maps.len());
            let hor = maps
                .hor
                .slice(ndarray::s![start..end, .., .., ..])
                .to_owned();
            let ver = maps
                .ver
                .slice(ndarray::s![start..end, .., .., ..])
                .to_owned();
            let poses = estimator.infer(&hor, &ver, &settings.options)?;
            for (i, poses) in poses.into_iter().enumerate() {
                samples.push(SampleResult {
                    file: path.display().to_string(),
                    index: start + i,
                    poses,
                });
            }
            start = end;
        }
        progress.inc(1);
    }
    progress.finish_and_clear();
    let report = Report::new(&settings, samples);
    output::write(&report, settings.format, &settings.output).map_err(|error| Failure {
        code: EXIT_BAD_INPUT,
        error,
    })
}
