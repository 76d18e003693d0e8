//! Embedding raptr: load a model once, estimate poses for a heatmap file, print them.
//!
//! ```text
//! cargo run --release --example estimate -- [WEIGHTS.safetensors CALIB.json INPUT.npz]
//! ```
//!
//! Without arguments it uses the bundled demo model (random weights: the poses mean nothing),
//! the bundled calibration and the bundled MMVR sample.

use raptr::{Estimator, InferOptions};

mod common;

fn main() -> anyhow::Result<()> {
    let (weights, calib, input) = common::inputs("estimate")?;
    let estimator = Estimator::load(&weights, &calib)?;
    let maps = raptr::input::read_npz(&input, estimator.model().config())?;
    let outcomes = estimator.infer(&maps.hor, &maps.ver, &InferOptions::default())?;
    for (sample, outcome) in outcomes.iter().enumerate() {
        // A sample fails alone (e.g. a map of NaN); the others keep their poses.
        let poses = match outcome {
            Ok(poses) => poses,
            Err(e) => {
                println!("sample {sample}: failed: {e}");
                continue;
            }
        };
        println!("sample {sample}: {} people", poses.len());
        for pose in poses {
            let head = &pose.joints[0];
            println!(
                "  score {:.3}: {} at world ({:.2}, {:.2}, {:.2}) m",
                pose.score, head.name, head.world[0], head.world[1], head.world[2]
            );
        }
    }
    Ok(())
}
