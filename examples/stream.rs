//! Embedding raptr in a gateway: one model shared by several radar streams, each on its own
//! thread, fed one frame pair at a time.
//!
//! ```text
//! cargo run --release --example stream -- [WEIGHTS.safetensors CALIB.json INPUT.npz]
//! ```
//!
//! Without arguments it uses the bundled demo model (random weights: the poses mean nothing),
//! the bundled calibration and the bundled MMVR sample, whose frames each stream replays with a
//! small gain of its own.

use std::sync::Arc;
use std::time::Instant;

use ndarray::s;
use raptr::{Estimator, InferOptions, PoseStream};

mod common;

fn main() -> anyhow::Result<()> {
    let (weights, calib, input) = common::inputs("stream")?;
    let estimator = Arc::new(Estimator::load(&weights, &calib)?);
    let maps = raptr::input::read_npz(&input, estimator.model().config())?;
    let frames = maps.hor.shape()[1];
    let started = Instant::now();
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let streams: Vec<_> = (0..3)
            .map(|radar| {
                let (estimator, maps) = (estimator.clone(), &maps);
                scope.spawn(move || -> anyhow::Result<String> {
                    let mut stream = PoseStream::new(estimator, InferOptions::default())?;
                    let mut people = Vec::new();
                    for id in 0..8u64 {
                        let f = id as usize % frames;
                        let gain = 1.0 + 0.1 * radar as f32;
                        let hor = maps.hor.slice(s![0, f, .., ..]).mapv(|v| v * gain);
                        let ver = maps.ver.slice(s![0, f, .., ..]).mapv(|v| v * gain);
                        let window = stream.push(id, hor.view(), ver.view())?;
                        people.push(match window.outcome {
                            Ok(poses) => poses.len().to_string(),
                            Err(e) => format!("failed ({e})"),
                        });
                    }
                    Ok(format!("radar {radar}: people per frame {people:?}"))
                })
            })
            .collect();
        for s in streams {
            println!("{}", s.join().expect("a stream thread panicked")?);
        }
        Ok(())
    })?;
    println!(
        "3 streams x 8 frames on one model in {:.2} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
