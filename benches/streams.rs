//! Streams sharing one model, each keeping its own scratch memory ([`raptr::Workspace`]): 1
//! and 2 streams of the `hiber` preset (random weights) on one `Estimator`, each on its own
//! pool of one worker, push frames; after a warm-up window each prints its milliseconds and
//! minor page faults per window (the fault count of the stream's worker thread, from
//! `getrusage(RUSAGE_THREAD)`; Linux only). A model that held the scratch itself would give it
//! to one stream at a time, and the others would fault a fresh pass in every window: the last
//! lines measure passes on every core with a fresh workspace each and with one kept.
//! `cargo bench --bench streams` (kernel path: `RAPTR_KERNELS`).

use std::sync::Arc;
use std::time::Instant;

use ndarray::Array2;
use raptr::{
    Config, Estimator, InferOptions, KernelPath, LoadOptions, Model, PoseStream, Workspace,
};

/// Windows each stream infers after its warm-up.
const WINDOWS: usize = 20;

fn preset(name: &str) -> Config {
    let path = format!("{}/weights/presets/{name}.json", env!("CARGO_MANIFEST_DIR"));
    Config::from_json(&std::fs::read_to_string(path).expect("the preset file"))
        .expect("a valid preset")
}

/// Minor page faults so far of `who`: the calling thread (`RUSAGE_THREAD`) or the process.
fn faults(who: libc::c_int) -> i64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: `usage` is a valid, writable `rusage`, and `who` one of getrusage's targets.
    let rc = unsafe { libc::getrusage(who, usage.as_mut_ptr()) };
    assert_eq!(rc, 0, "getrusage");
    // SAFETY: getrusage succeeded, so it wrote the whole struct.
    unsafe { usage.assume_init() }.ru_minflt
}

/// A frame pair of positive "power" values, different per frame.
fn frame(cfg: &Config, i: usize) -> (Array2<f32>, Array2<f32>) {
    let view = |[d, l]: [usize; 2], salt: usize| {
        Array2::from_shape_fn((d, l), |(r, c)| {
            1.0 + ((r * 31 + c * 17 + i * 7 + salt) % 97) as f32 / 10.0
        })
    };
    (view(cfg.hor_shape, 0), view(cfg.ver_shape, 1))
}

/// Runs `streams` streams at once on `estimator`; per stream, (ms, faults) per window.
fn run(estimator: &Arc<Estimator>, streams: usize) -> Vec<(f64, f64)> {
    let options = InferOptions::builder().threshold(0.0).build().unwrap();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..streams)
            .map(|_| {
                let estimator = Arc::clone(estimator);
                let options = options.clone();
                s.spawn(move || {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(1)
                        .build()
                        .unwrap();
                    pool.install(|| {
                        let cfg = estimator.model().config().clone();
                        let mut stream = PoseStream::new(estimator, options).unwrap();
                        let t = cfg.num_frames;
                        // The first window of a full T frames warms the workspace up.
                        for i in 0..t {
                            let (h, v) = frame(&cfg, i);
                            stream.push(i as u64, h.view(), v.view()).unwrap();
                        }
                        let (start, before) = (Instant::now(), faults(libc::RUSAGE_THREAD));
                        for i in t..t + WINDOWS {
                            let (h, v) = frame(&cfg, i);
                            stream.push(i as u64, h.view(), v.view()).unwrap();
                        }
                        let ms = start.elapsed().as_secs_f64() * 1e3 / WINDOWS as f64;
                        let faults = (faults(libc::RUSAGE_THREAD) - before) as f64 / WINDOWS as f64;
                        (ms, faults)
                    })
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

/// Batch-1 passes on rayon's global pool (every core), with a fresh workspace each pass, then
/// with one kept; (ms, faults) per pass of each, the faults of the whole process.
fn fresh_and_kept(estimator: &Estimator) -> [(f64, f64); 2] {
    let cfg = estimator.model().config();
    let (t, [d, w], h) = (cfg.num_frames, cfg.hor_shape, cfg.ver_shape[1]);
    let hor = ndarray::Array4::from_elem((1, t, d, w), 2.0f32);
    let ver = ndarray::Array4::from_elem((1, t, d, h), 3.0f32);
    let (options, pre) = (InferOptions::default(), estimator.preprocess());
    let mut workspace = Workspace::default();
    let mut measure = |keep: bool| {
        let mut pass = || {
            let fresh = &mut Workspace::default();
            let ws = if keep { &mut workspace } else { fresh };
            estimator.infer_in(&hor, &ver, pre, &options, ws).unwrap();
        };
        pass();
        let (start, before) = (Instant::now(), faults(libc::RUSAGE_SELF));
        for _ in 0..WINDOWS {
            pass();
        }
        let ms = start.elapsed().as_secs_f64() * 1e3 / WINDOWS as f64;
        (
            ms,
            (faults(libc::RUSAGE_SELF) - before) as f64 / WINDOWS as f64,
        )
    };
    [measure(false), measure(true)]
}

fn main() {
    let cfg = preset("hiber");
    let kernels = KernelPath::from_env().unwrap_or_else(|e| panic!("{e}"));
    let options = LoadOptions {
        kernels,
        ..Default::default()
    };
    let model = Model::random(cfg, 0, &options).unwrap();
    let calibration = raptr::bundled::hiber_calibration().unwrap();
    let estimator = Arc::new(Estimator::new(model, calibration));
    for streams in [1, 2] {
        for (k, (ms, faults)) in run(&estimator, streams).into_iter().enumerate() {
            println!(
                "hiber {kernels}, {streams} stream(s) on one model, stream {k}: \
                 {ms:.1} ms/window, {faults:.1} minor page faults/window"
            );
        }
    }
    let [fresh, kept] = fresh_and_kept(&estimator);
    for (what, (ms, faults)) in [("a fresh workspace each pass", fresh), ("one kept", kept)] {
        println!(
            "hiber {kernels}, batch 1 on the global pool, {what}: {ms:.1} ms/pass, {faults:.1} \
             minor page faults/pass (process)"
        );
    }
}
