//! The radar front end on one frame pair: the IWR1843-like description of
//! `weights/radar/iwr1843.json` (per view 256 samples, 192 chirps = 64 loops x 3 TX, 4 RX,
//! 8 azimuth virtual antennas, a 64-point angle FFT) onto MMVR's 256 x 128 grids and HIBER's
//! 160 x 200 ones.
//!
//! `cargo bench --bench radar` (threads: `RAYON_NUM_THREADS`, default all cores).

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use raptr::radar::{simulate_frame, Grid, HeatmapChain, RadarDescription, Reflector, View};
use raptr::synth::Rng;

fn frame_pair(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/radar/iwr1843.json");
    let radar = RadarDescription::load(&path).unwrap();
    let reflectors: Vec<Reflector> = (0..20)
        .map(|i| Reflector {
            position: [
                0.1 * i as f64 - 1.0,
                0.05 * i as f64 - 0.5,
                3.0 + 0.02 * i as f64,
            ],
            velocity: [0.0, 0.0, -0.5],
            amplitude: 300.0,
        })
        .collect();
    for grid in ["mmvr", "hiber"] {
        let views = [View::Horizontal, View::Vertical].map(|view| {
            let chain = HeatmapChain::new(&radar, &Grid::preset(grid, view).unwrap()).unwrap();
            let frame = simulate_frame(&radar, view, &reflectors, 0.0, 2.0, &mut Rng::new(1));
            (chain, frame)
        });
        c.bench_function(
            &format!("radar frame pair (2 views, iwr1843 -> {grid} grid)"),
            |b| {
                b.iter(|| {
                    for (chain, frame) in &views {
                        std::hint::black_box(chain.heatmap(frame).unwrap());
                    }
                })
            },
        );
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = frame_pair
}
criterion_main!(benches);
