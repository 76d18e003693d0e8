//! What the binary shows people on the terminal: progress bars, counted nouns, percentiles of
//! summary lines.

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

/// The `p`-th percentile of sorted, non-empty values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// `", {what} p50 X ms, p99 Y ms"` of latencies in ms (sorted here); empty for none.
pub fn latency_percentiles(latencies: &mut [f64], what: &str) -> String {
    latencies.sort_by(f64::total_cmp);
    if latencies.is_empty() {
        return String::new();
    }
    format!(
        ", {what} p50 {:.1} ms, p99 {:.1} ms",
        percentile(latencies, 0.5),
        percentile(latencies, 0.99)
    )
}
