//! A short concurrency soak (the long one: `cargo bench --bench soak`).

mod common;

#[path = "common/soak.rs"]
mod soak;

use common::{fixture_dir, golden, tensor};
use raptr::Model;

/// Worker-thread counts may change the order of floating-point sums; the kernels split work
/// by output, never a sum, so the measured spread is 0. The bound leaves room for a future
/// kernel that splits sums.
const WORKER_SPREAD_TOL: f32 = 1e-5;

#[test]
fn one_model_shared_by_eight_threads_gives_single_threaded_results() {
    let model = Model::load(fixture_dir("tiny").join("model.safetensors")).unwrap();
    let g = golden("tiny");
    let inputs = soak::inputs(&tensor(&g["pre.hor"]), &tensor(&g["pre.ver"]), 12);
    let distinct = soak::outputs(&model, &inputs[0]) != soak::outputs(&model, &inputs[5]);
    assert!(distinct, "the inputs differ, so must the results");
    assert_eq!(soak::shared_model_mismatches(&model, &inputs, 8, 25), 0);
    let spread = soak::worker_count_spread(&model, &inputs, &[1, 2, 4]);
    assert!(
        spread <= WORKER_SPREAD_TOL,
        "1, 2 and 4 workers differ by {spread}"
    );
}
