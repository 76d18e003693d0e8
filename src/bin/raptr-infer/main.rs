//! `raptr-infer`: radar heatmaps in, 3D poses out. A thin shell over the raptr library.
//!
//! Imports go one way: `main` wires the subcommands; each subcommand uses `args` (the flags),
//! `load` (flags to library objects), `output`, `report_writer`, `failure` and `terminal`,
//! which import none of the subcommands.

mod args;
mod evaluate;
mod failure;
mod infer;
mod inspect;
#[cfg(feature = "radar")]
mod live;
mod load;
mod output;
#[cfg(feature = "radar")]
mod radar;
#[cfg(feature = "render")]
mod render;
mod report_writer;
mod stream;
mod terminal;

use std::process::ExitCode;

use clap::Parser;

use args::{Cli, Command};
use failure::Failure;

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

/// Runs the subcommand the flags name (inference without one).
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
        #[cfg(feature = "radar")]
        Some(Command::Live(args)) => live::live(args),
        #[cfg(feature = "radar")]
        Some(Command::Send(args)) => live::send(args),
        #[cfg(feature = "render")]
        Some(Command::Render(args)) => render::render(args),
        None => infer::infer(infer::Settings::resolve(cli.infer)?),
    }
}
