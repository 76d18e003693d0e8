//! The raptr side of `benches/compare.py`: load a weight file, time the forward pass at batch 1
//! and at a larger batch on the same input, and print one JSON line of figures.
//!
//! ```text
//! cargo run --release --example timing -- WEIGHTS INPUT.npz [ITERATIONS] [JOINTS_OUT.npy]
//! ```
//!
//! Also times a stream (`PoseStream::push`, one window a frame: fps, p50 and p99 latency).
//!
//! WEIGHTS is a weight file, or a config `.json` (a preset of `weights/presets/`) for a model of
//! that config with seeded random weights (`Model::random`, seed 0), to time a preset without
//! exporting one.
//!
//! INPUT holds preprocessed `hor`, `ver` `[B, T, D, L]`; the first sample is the batch-1 input,
//! all B samples the batch input. The joints of the batch (`[B, N, K, 3]`, normalised) are
//! written to JOINTS_OUT for the agreement check. Threads: `RAYON_NUM_THREADS`; kernel path:
//! `RAPTR_KERNELS` (the fastest this CPU runs when unset), reported as `kernels`.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use ndarray::s;
use raptr::config::ViewPreprocess;
use raptr::{Estimator, InferOptions, KernelPath, LoadOptions, Model, PoseStream, Workspace};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The median time of `iterations` calls of `f`, in ms.
fn median_ms<T>(iterations: usize, mut f: impl FnMut() -> raptr::Result<T>) -> anyhow::Result<f64> {
    let times = (0..iterations)
        .map(|_| {
            let t = Instant::now();
            f()?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(median(times))
}

/// Peak resident memory of this process, in MiB (Linux `VmHWM`).
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [weights, input, rest @ ..] = args.as_slice() else {
        anyhow::bail!("usage: timing WEIGHTS INPUT.npz [ITERATIONS] [JOINTS_OUT.npy]");
    };
    let iterations: usize = rest.first().map(|s| s.parse()).transpose()?.unwrap_or(20);
    let t0 = Instant::now();
    let kernels = KernelPath::from_env()?;
    let opts = LoadOptions {
        kernels,
        ..Default::default()
    };
    let model = if weights.ends_with(".json") {
        let config = raptr::config::Config::from_json(&std::fs::read_to_string(weights)?)?;
        Model::random(config, 0, &opts)?
    } else {
        Model::load_with(PathBuf::from(weights), &opts)?
    };
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let maps = raptr::input::read_npz(input, model.config())?;
    let to_tensor = |a: &ndarray::Array4<f32>| -> anyhow::Result<Tensor> {
        Ok(Tensor::from_vec(
            a.iter().copied().collect::<Vec<f32>>(),
            a.shape(),
            &Device::Cpu,
        )?)
    };
    let (hor, ver) = (to_tensor(&maps.hor)?, to_tensor(&maps.ver)?);
    let batch = hor.dim(0)?;
    let (hor1, ver1) = (hor.narrow(0, 0, 1)?, ver.narrow(0, 0, 1)?);
    // One workspace for every pass, as a worker or a stream keeps one.
    let mut workspace = Workspace::default();
    let mut time = |h: &Tensor, v: &Tensor, n: usize| -> anyhow::Result<Vec<f64>> {
        model.forward_in(h, v, &mut workspace)?; // warm-up
        (0..n)
            .map(|_| {
                let t = Instant::now();
                model.forward_in(h, v, &mut workspace)?;
                Ok(t.elapsed().as_secs_f64() * 1e3)
            })
            .collect()
    };
    let b1 = median(time(&hor1, &ver1, iterations)?);
    // Each stage at batch 1, on the previous stage's output.
    let mut workspace = Workspace::default();
    let levels = model.backbone_levels_in(&hor1, &ver1, &mut workspace)?;
    let memory = model.encode_in(&levels, &mut workspace)?;
    let (poses, _) = model.decode_poses(&memory)?;
    let backbone_ms = median_ms(iterations, || {
        model.backbone_levels_in(&hor1, &ver1, &mut workspace)
    })?;
    let encoder_ms = median_ms(iterations, || model.encode_in(&levels, &mut workspace))?;
    let pose_ms = median_ms(iterations, || model.decode_poses(&memory))?;
    let joint_ms = median_ms(iterations, || model.refine_joints(&poses, &memory))?;
    let bn = median(time(&hor, &ver, (iterations / 4).max(3))?);
    if let Some(out) = rest.get(1) {
        let joints = model.forward(&hor, &ver)?.joints;
        let shape: Vec<u64> = joints.dims().iter().map(|&d| d as u64).collect();
        let data: Vec<f32> = joints.flatten_all()?.to_vec1()?;
        use npyz::WriterBuilder;
        let mut w = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(&shape)
            .writer(std::fs::File::create(out)?)
            .begin_nd()?;
        w.extend(data)?;
        w.finish()?;
    }
    // Streaming as a gateway streams: `PoseStream::push`, one frame pair and one window a
    // frame (preprocessing, the window's stacking, the model, the poses and their tracks), back
    // to back as from a radar that never waits, the frames taken in turn from the input's
    // samples. The input is preprocessed already, so the stream's preprocessing is the
    // identity; the calibration only places joints in the world: the bundled one serves.
    let frames = 4 * iterations;
    let estimator = Arc::new(
        Estimator::new(model, raptr::bundled::calibration()?)
            .with_preprocess(ViewPreprocess::identity()),
    );
    let mut pose_stream = PoseStream::new(estimator, InferOptions::default())?;
    let t = maps.hor.dim().1;
    // Frame k: sample (k / T) % B's frame k % T, of both views.
    let frame = |k: usize| {
        let (sample, f) = ((k / t) % batch, k % t);
        (
            maps.hor.slice(s![sample, f, .., ..]),
            maps.ver.slice(s![sample, f, .., ..]),
        )
    };
    let started = Instant::now();
    let mut stream: Vec<f64> = (0..frames)
        .map(|k| {
            let (h, v) = frame(k);
            let at = Instant::now();
            pose_stream.push(k as u64, h, v)?;
            Ok(at.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<anyhow::Result<_>>()?;
    let stream_fps = frames as f64 / started.elapsed().as_secs_f64();
    stream.sort_by(f64::total_cmp);
    let percentile = |q: f64| stream[((frames - 1) as f64 * q).round() as usize];
    println!(
        "{}",
        serde_json::json!({
            "kernels": kernels.to_string(),
            "load_ms": load_ms,
            "latency_ms_b1": b1,
            "backbone_ms_b1": backbone_ms,
            "encoder_ms_b1": encoder_ms,
            "pose_decoder_ms_b1": pose_ms,
            "joint_decoder_ms_b1": joint_ms,
            "batch": batch,
            "latency_ms_batch": bn,
            "throughput_per_s": batch as f64 / (bn / 1e3),
            "stream_frames": frames,
            "stream_fps": stream_fps,
            "stream_p50_ms": percentile(0.5),
            "stream_p99_ms": percentile(0.99),
            "peak_rss_mib": peak_rss_mib(),
        })
    );
    Ok(())
}
