//! The forward pass of the `hiber` and `mmvr` presets with random weights made at bench time:
//! whole model at batch 1 and 8, and each stage at batch 1. The backbone bench prints its FLOP
//! count and achieved GFLOP/s. `cargo bench --bench forward` (threads: `RAYON_NUM_THREADS`).
//!
//! The kernels alone: `cargo bench -p raptr-kernels`. Against other runtimes:
//! `python benches/compare.py`.

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion};
use raptr::{Config, KernelPath, LoadOptions, Model, Workspace};

fn preset(name: &str) -> Config {
    let path = format!("{}/weights/presets/{name}.json", env!("CARGO_MANIFEST_DIR"));
    Config::from_json(&std::fs::read_to_string(path).expect("the preset file"))
        .expect("a valid preset")
}

fn inputs(cfg: &Config, batch: usize) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let t = cfg.num_frames;
    let hor = Tensor::randn(
        0f32,
        1.0,
        (batch, t, cfg.hor_shape[0], cfg.hor_shape[1]),
        &dev,
    )
    .unwrap();
    let ver = Tensor::randn(
        0f32,
        1.0,
        (batch, t, cfg.ver_shape[0], cfg.ver_shape[1]),
        &dev,
    )
    .unwrap();
    (hor, ver)
}

/// Multiply-adds x 2 of ResNet-18's convolutions for one map of `shape`.
fn backbone_flops(cfg: &Config, shape: [usize; 2]) -> f64 {
    let w = cfg.backbone_width;
    let out = |n: usize, stride: usize, k: usize, pad: usize| (n + 2 * pad - k) / stride + 1;
    let (mut r, mut c) = (out(shape[0], 2, 7, 3), out(shape[1], 2, 7, 3));
    let mut flops = 2.0 * (r * c * w * cfg.num_frames * 49) as f64;
    r = out(r, 2, 3, 1);
    c = out(c, 2, 3, 1);
    let mut cin = w;
    for (i, cout) in [w, 2 * w, 4 * w, 8 * w].into_iter().enumerate() {
        let stride = if i == 0 { 1 } else { 2 };
        let (r2, c2) = (out(r, stride, 3, 1), out(c, stride, 3, 1));
        flops += 2.0 * (r2 * c2 * cout * cin * 9) as f64; // block 0, conv1
        flops += 3.0 * 2.0 * (r2 * c2 * cout * cout * 9) as f64; // block 0 conv2, block 1
        if stride != 1 || cin != cout {
            flops += 2.0 * (r2 * c2 * cout * cin) as f64; // downsample
        }
        (r, c, cin) = (r2, c2, cout);
    }
    flops
}

fn bench_preset(c: &mut Criterion, name: &str) {
    let cfg = preset(name);
    let kernels = KernelPath::from_env().unwrap_or_else(|e| panic!("{e}"));
    let model = Model::random(
        cfg.clone(),
        0,
        &LoadOptions {
            kernels,
            ..Default::default()
        },
    )
    .unwrap();
    let mut group = c.benchmark_group(format!("{name} {kernels}"));
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(5));
    // One workspace for every pass, as a worker or a stream keeps one.
    let mut ws = Workspace::default();
    for batch in [1, 8] {
        let (hor, ver) = inputs(&cfg, batch);
        group.bench_function(format!("forward b{batch}"), |b| {
            b.iter(|| model.forward_in(&hor, &ver, &mut ws).unwrap())
        });
    }
    let (hor, ver) = inputs(&cfg, 1);
    let flops = backbone_flops(&cfg, cfg.hor_shape) + backbone_flops(&cfg, cfg.ver_shape);
    let t = Instant::now();
    let runs = 5;
    for _ in 0..runs {
        model.backbone_levels_in(&hor, &ver, &mut ws).unwrap();
    }
    let secs = t.elapsed().as_secs_f64() / runs as f64;
    println!(
        "{name} {kernels} backbone: {:.2} GFLOP (both views), {:.0} GFLOP/s",
        flops / 1e9,
        flops / secs / 1e9
    );
    group.bench_function("stage backbone", |b| {
        b.iter(|| model.backbone_levels_in(&hor, &ver, &mut ws).unwrap())
    });
    let levels = model.backbone_levels_in(&hor, &ver, &mut ws).unwrap();
    group.bench_function("stage encoder", |b| {
        b.iter(|| model.encode_in(&levels, &mut ws).unwrap())
    });
    let memory = model.encode_in(&levels, &mut ws).unwrap();
    group.bench_function("stage pose decoder", |b| {
        b.iter(|| model.decode_poses(&memory).unwrap())
    });
    let (poses, _) = model.decode_poses(&memory).unwrap();
    group.bench_function("stage joint decoder", |b| {
        b.iter(|| model.refine_joints(&poses, &memory).unwrap())
    });
    group.finish();
}

fn hiber(c: &mut Criterion) {
    bench_preset(c, "hiber");
}

fn mmvr(c: &mut Criterion) {
    bench_preset(c, "mmvr");
}

criterion_group!(benches, hiber, mmvr);
criterion_main!(benches);
