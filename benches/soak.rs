//! The long concurrency soak: one model (the mmvr-small fixture) shared by 8 threads, 200
//! inferences each on 16 differing inputs, against the single-threaded results bit for bit;
//! then the spread between 1, 2 and 4 worker threads. Prints the figures; fails on a mismatch.
//!
//! `cargo bench --bench soak` (kernel path: `RAPTR_KERNELS`).

use std::path::Path;
use std::time::Instant;

use raptr::{KernelPath, LoadOptions, Model};

#[path = "../tests/common/mod.rs"]
mod common;
#[path = "../tests/common/soak.rs"]
mod soak;

fn main() {
    let kernels = KernelPath::from_env().unwrap_or_else(|e| panic!("{e}"));
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/fixtures/mmvr-small");
    let model = Model::load_with(
        dir.join("model.safetensors"),
        &LoadOptions {
            kernels,
            ..Default::default()
        },
    )
    .unwrap();
    let g = common::golden("mmvr-small");
    let inputs = soak::inputs(
        &common::tensor(&g["pre.hor"]),
        &common::tensor(&g["pre.ver"]),
        16,
    );
    let (threads, per_thread) = (8, 200);
    let t = Instant::now();
    let mismatches = soak::shared_model_mismatches(&model, &inputs, threads, per_thread);
    let secs = t.elapsed().as_secs_f64();
    let spread = soak::worker_count_spread(&model, &inputs, &[1, 2, 4]);
    println!(
        "soak ({kernels}): {threads} threads x {per_thread} inferences in {secs:.1} s, \
         {mismatches} differ from the single-threaded results; 1/2/4 workers spread {spread:e}"
    );
    assert_eq!(mismatches, 0, "results differ under concurrency");
}
