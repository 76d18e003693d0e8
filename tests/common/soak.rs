//! The concurrency soak: one model shared by many threads gives the results of a
//! single-threaded run, bit for bit, and any worker-thread count agrees within a bound.

use candle_core::Tensor;
use raptr::Model;

/// Joints and scores of one forward pass, flattened.
pub fn outputs(model: &Model, (hor, ver): &(Tensor, Tensor)) -> Vec<f32> {
    let out = model.forward(hor, ver).expect("a forward pass");
    let mut v: Vec<f32> = out.joints.flatten_all().unwrap().to_vec1().unwrap();
    v.extend(out.scores.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    v
}

/// `count` differing inputs: `hor`, `ver` plus seeded noise of growing amplitude.
pub fn inputs(hor: &Tensor, ver: &Tensor, count: usize) -> Vec<(Tensor, Tensor)> {
    (0..count)
        .map(|i| {
            let noise = |t: &Tensor, seed: u64| {
                let n = t.elem_count();
                let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
                let data: Vec<f32> = (0..n)
                    .map(|_| {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
                    })
                    .collect();
                let noise = Tensor::from_vec(data, t.shape(), t.device()).unwrap();
                (t + (noise * (0.1 * i as f64)).unwrap()).unwrap()
            };
            (noise(hor, 2 * i as u64), noise(ver, 2 * i as u64 + 1))
        })
        .collect()
}

/// `threads` threads share `model`, each running `per_thread` inferences on the inputs in its
/// own order; returns how many results differ in any bit from the single-threaded ones.
pub fn shared_model_mismatches(
    model: &Model,
    inputs: &[(Tensor, Tensor)],
    threads: usize,
    per_thread: usize,
) -> usize {
    let want: Vec<Vec<f32>> = inputs.iter().map(|x| outputs(model, x)).collect();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let want = &want;
                s.spawn(move || {
                    (0..per_thread)
                        .filter(|i| {
                            let k = (t * 7 + i * 3) % inputs.len();
                            let got = outputs(model, &inputs[k]);
                            got.iter()
                                .zip(&want[k])
                                .any(|(a, b)| a.to_bits() != b.to_bits())
                        })
                        .count()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).sum()
    })
}

/// The largest difference between the results with each of `workers` rayon threads and with
/// the first count.
pub fn worker_count_spread(model: &Model, inputs: &[(Tensor, Tensor)], workers: &[usize]) -> f32 {
    let run = |n: usize| -> Vec<Vec<f32>> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap();
        pool.install(|| inputs.iter().map(|x| outputs(model, x)).collect())
    };
    let first = run(workers[0]);
    workers[1..]
        .iter()
        .flat_map(|&n| {
            let other = run(n);
            let diffs: Vec<f32> = first
                .iter()
                .zip(&other)
                .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
                .collect();
            diffs
        })
        .fold(0.0, f32::max)
}
