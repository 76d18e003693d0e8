//! The raptr side of `benches/compare.py`: load a weight file, time the forward pass at batch 1
//! and at a larger batch on the same input, and print one JSON line of figures.
//!
//! ```text
//! cargo run --release --example timing -- WEIGHTS INPUT.npz [ITERATIONS] [JOINTS_OUT.npy]
//! ```
//!
//! INPUT holds preprocessed `hor`, `ver` `[B, T, D, L]`; the first sample is the batch-1 input,
//! all B samples the batch input. The joints of the batch (`[B, N, K, 3]`, normalised) are
//! written to JOINTS_OUT for the agreement check. Threads: `RAYON_NUM_THREADS`.

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor};
use raptr::Model;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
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
    let model = Model::load(&PathBuf::from(weights))?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let maps = raptr::input::read_npz(input.as_ref(), model.config())?;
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
    let time = |h: &Tensor, v: &Tensor, n: usize| -> anyhow::Result<Vec<f64>> {
        model.forward(h, v)?; // warm-up
        (0..n)
            .map(|_| {
                let t = Instant::now();
                model.forward(h, v)?;
                Ok(t.elapsed().as_secs_f64() * 1e3)
            })
            .collect()
    };
    let b1 = median(time(&hor1, &ver1, iterations)?);
    let backbone: Vec<f64> = (0..iterations)
        .map(|_| {
            let t = Instant::now();
            model.backbone_levels(&hor1, &ver1)?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<anyhow::Result<_>>()?;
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
    println!(
        "{}",
        serde_json::json!({
            "load_ms": load_ms,
            "latency_ms_b1": b1,
            "backbone_ms_b1": median(backbone),
            "batch": batch,
            "latency_ms_batch": bn,
            "throughput_per_s": batch as f64 / (bn / 1e3),
            "peak_rss_mib": peak_rss_mib(),
        })
    );
    Ok(())
}
