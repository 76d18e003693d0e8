//! What the binary shows people on the terminal: progress bars and counted nouns.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A progress bar on stderr, hidden when `quiet` or when stderr is not a terminal.
pub fn progress_bar(total: usize, quiet: bool, what: &str) -> ProgressBar {
    let progress = if quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(total as u64)
    };
    let template = format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}} eta {{eta}}");
    progress.set_style(ProgressStyle::with_template(&template).expect("a valid template"));
    progress
}

/// `n` with its noun, singular or plural: `1 sample`, `2 samples`.
pub fn count(n: usize, noun: &str) -> String {
    match n {
        1 => format!("1 {noun}"),
        _ => format!("{n} {noun}s"),
    }
}
