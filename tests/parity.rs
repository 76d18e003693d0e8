//! Parity with the PyTorch reference: every stage of every golden fixture, in f32, on every
//! kernel path this CPU runs (`RAPTR_KERNELS` narrows the run to one).

mod common;

use common::{fixture_dir, golden, kernel_paths, max_abs_error, tensor, values};
use raptr::{KernelPath, LoadOptions, Model};

/// Every fixture with every kernel path to test.
fn fixtures_on_every_path() -> Vec<(&'static str, KernelPath)> {
    FIXTURES
        .into_iter()
        .flat_map(|name| kernel_paths().map(move |k| (name, k)))
        .collect()
}

/// A fixture's model, packed for `kernels`.
fn fixture_model(name: &str, kernels: KernelPath) -> Model {
    fixture_model_on(name, kernels, None)
}

/// [`fixture_model`] on a pool of its own of `threads` workers (`None`: the global pool).
fn fixture_model_on(name: &str, kernels: KernelPath, threads: Option<usize>) -> Model {
    let path = fixture_dir(name).join("model.safetensors");
    Model::load_with(&path, &LoadOptions { kernels, threads }).unwrap()
}

/// Allowed absolute error per stage, relative to the stage's scale when that exceeds 1
/// (backbone activations reach ~100).
const STAGE_TOL: f64 = 1e-4;

const FIXTURES: [&str; 2] = ["tiny", "mmvr-small"];

/// Stages that are coordinates or inputs, checked by other tests.
fn is_model_stage(key: &str) -> bool {
    let other = [
        "input.",
        "pre.",
        "radar_joints",
        "initial_radar_joints",
        "world_joints",
        "image_joints",
    ];
    !other.iter().any(|o| key.starts_with(o))
}

#[test]
fn preprocessing_matches_reference() {
    for name in FIXTURES {
        let g = golden(name);
        let model = Model::load(fixture_dir(name).join("model.safetensors")).unwrap();
        for view in ["hor", "ver"] {
            let pre = if view == "hor" {
                &model.config().preprocess.hor
            } else {
                &model.config().preprocess.ver
            };
            let mut data: Vec<f32> = g[&format!("input.{view}")]
                .iter()
                .map(|&x| x as f32)
                .collect();
            pre.apply(&mut data);
            let got: Vec<f64> = data.iter().map(|&x| x as f64).collect();
            let want: Vec<f64> = g[&format!("pre.{view}")].iter().copied().collect();
            let (err, _) = max_abs_error(&got, &want);
            assert!(err <= 1e-5, "{name} {view}: preprocessing error {err}");
        }
    }
}

/// Runs fixture `name`'s reference input through `model` and checks every stage against the
/// reference.
fn assert_stages_match(name: &str, model: &Model) {
    let g = golden(name);
    let (_, stages) = model
        .forward_with_stages(&tensor(&g["pre.hor"]), &tensor(&g["pre.ver"]))
        .unwrap();
    let name = format!("{name} ({})", model.kernels());
    let mut checked = 0;
    for (key, want) in g.iter().filter(|(k, _)| is_model_stage(k)) {
        let got = stages
            .get(key)
            .unwrap_or_else(|| panic!("{name}: the engine has no stage {key}"));
        assert_eq!(got.elem_count(), want.len(), "{name} {key}: size");
        let want: Vec<f64> = want.iter().copied().collect();
        let (err, scale) = max_abs_error(&values(got), &want);
        let tol = STAGE_TOL * scale.max(1.0);
        assert!(
            err <= tol,
            "{name} {key}: max error {err:.3e} > {tol:.1e} (scale {scale:.2})"
        );
        checked += 1;
    }
    assert!(checked >= 20, "{name}: only {checked} stages compared");
}

#[test]
fn every_stage_matches_reference() {
    for (name, kernels) in fixtures_on_every_path() {
        let model = fixture_model(name, kernels);
        assert_eq!(model.kernels(), kernels);
        assert_stages_match(name, &model);
    }
}

/// Levels of the two views from batches of different sizes are an error naming the views, not
/// a panic (the encoder copies both views into one buffer), and a pass after it still matches
/// the reference.
#[test]
fn levels_of_different_batches_are_an_error() {
    for (name, kernels) in fixtures_on_every_path() {
        let g = golden(name);
        let model = fixture_model(name, kernels);
        let (hor, ver) = (tensor(&g["pre.hor"]), tensor(&g["pre.ver"]));
        let two = |x: &candle_core::Tensor| candle_core::Tensor::cat(&[x, x], 0).unwrap();
        let [hor_levels, _] = model.backbone_levels(&hor, &ver).unwrap();
        let [_, ver_levels] = model.backbone_levels(&two(&hor), &two(&ver)).unwrap();
        let err = model
            .encode(&[hor_levels, ver_levels])
            .unwrap_err()
            .to_string();
        // One encoder path for views of one geometry (stacked) and of two: it names the views.
        assert!(err.contains("vertical view"), "{name}: {err}");
        assert_stages_match(name, &model);
    }
}

/// The backbone keeps its maps' memory from one pass for the next: a pass after one on other
/// inputs (a batch of two, the reference input negated and tripled, so larger maps of other
/// values) still matches the reference at every stage.
#[test]
fn a_pass_after_another_matches_reference() {
    for (name, kernels) in fixtures_on_every_path() {
        let g = golden(name);
        let model = fixture_model(name, kernels);
        let other = |x: candle_core::Tensor| {
            candle_core::Tensor::cat(&[&x.neg().unwrap(), &(x * 3.0).unwrap()], 0).unwrap()
        };
        let (hor, ver) = (other(tensor(&g["pre.hor"])), other(tensor(&g["pre.ver"])));
        model.forward(&hor, &ver).unwrap();
        assert_stages_match(name, &model);
    }
}

/// Batches are no approximation: each of eight inputs in one batch (the reference input, itself
/// a batch, scaled by a factor of its own, every other one negated) matches the same input run
/// alone within 1e-6 at every stage (relative to the stage's scale above 1), and in its outputs
/// when the batch is shared among workers a sample at a time, so that results, and reports made
/// at different batch sizes, agree.
#[test]
fn each_sample_of_a_batch_matches_it_alone() {
    const BATCH_TOL: f64 = 1e-6;
    const BATCH: usize = 8;
    for (name, kernels) in fixtures_on_every_path() {
        let g = golden(name);
        let model = fixture_model(name, kernels);
        let sample = |x: &candle_core::Tensor, k: usize| {
            let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
            (x * (sign * (1.0 + 0.25 * k as f64))).unwrap()
        };
        let (hor, ver) = (tensor(&g["pre.hor"]), tensor(&g["pre.ver"]));
        let batch = |x: &candle_core::Tensor| {
            let samples: Vec<_> = (0..BATCH).map(|k| sample(x, k)).collect();
            candle_core::Tensor::cat(&samples, 0).unwrap()
        };
        let (_, together) = model
            .forward_with_stages(&batch(&hor), &batch(&ver))
            .unwrap();
        // Each input alone, through the path that never shares a batch among workers.
        let mut alone_outputs = Vec::new();
        for k in 0..BATCH {
            let (output, alone) = model
                .forward_with_stages(&sample(&hor, k), &sample(&ver, k))
                .unwrap();
            alone_outputs.push(output);
            let mut checked = 0;
            for (key, want) in &alone {
                let got = &together[key];
                // Batched stages hold the eight inputs' samples one input after another;
                // the others (positions, embeddings) do not depend on the batch.
                let per = want.dim(0).unwrap();
                let got = if got.dim(0).unwrap() == BATCH * per {
                    got.narrow(0, k * per, per).unwrap()
                } else {
                    got.clone()
                };
                assert_eq!(got.dims(), want.dims(), "{name} {key}: shape");
                let (err, scale) = max_abs_error(&values(&got), &values(want));
                let tol = BATCH_TOL * scale.max(1.0);
                assert!(
                    err <= tol,
                    "{name} ({kernels}) sample {k} {key}: max error {err:.3e} > {tol:.1e} \
                     against the sample alone"
                );
                checked += 1;
            }
            assert!(checked >= 20, "{name}: only {checked} stages compared");
        }
        // The batch shared among three workers a sample at a time, against each input alone.
        let shared = fixture_model_on(name, kernels, Some(3));
        let out = shared.forward(&batch(&hor), &batch(&ver)).unwrap();
        for (k, alone) in alone_outputs.iter().enumerate() {
            for (what, got, want) in [
                ("joints", &out.joints, &alone.joints),
                ("initial joints", &out.initial_joints, &alone.initial_joints),
                ("scores", &out.scores, &alone.scores),
            ] {
                let per = want.dim(0).unwrap();
                let got = got.narrow(0, k * per, per).unwrap();
                assert_eq!(got.dims(), want.dims(), "{name} {what}: shape");
                let (err, scale) = max_abs_error(&values(&got), &values(want));
                let tol = BATCH_TOL * scale.max(1.0);
                assert!(
                    err <= tol,
                    "{name} ({kernels}) sample {k} {what}, shared among workers: max error \
                     {err:.3e} > {tol:.1e} against the sample alone"
                );
            }
        }
    }
}

/// World joints through the estimator (threshold 0: every query) against the reference:
/// the largest world error in metres, and the largest pixel error relative to max(|pixel|, 100).
fn world_error(name: &str, model: Model) -> (f64, f64) {
    let g = golden(name);
    let calib = raptr::Calibration::load(fixture_dir("calib.json")).unwrap();
    let est = raptr::Estimator::new(model, calib);
    let out = est
        .model()
        .forward(&tensor(&g["pre.hor"]), &tensor(&g["pre.ver"]))
        .unwrap();
    let opts = raptr::InferOptions {
        threshold: 0.0,
        max_people: None,
        initial_poses: true,
        ..Default::default()
    };
    let want = &g["world_joints"];
    let want_px = &g["image_joints"];
    let (mut err, mut px_err): (f64, f64) = (0.0, 0.0);
    for (b, outcome) in est.poses(&out, &opts).unwrap().iter().enumerate() {
        let poses = outcome.as_ref().expect("finite output for every sample");
        assert_eq!(
            poses.len(),
            want.shape()[1],
            "every query is reported at threshold 0"
        );
        for pose in poses {
            for (k, joint) in pose.joints.iter().enumerate() {
                for c in 0..3 {
                    err = err.max((joint.world[c] - want[[b, pose.query, k, c]]).abs());
                }
                let px = joint.pixel.expect("the fixture camera sees every joint");
                for c in 0..2 {
                    let w = want_px[[b, pose.query, k, c]];
                    px_err = px_err.max((px[c] - w).abs() / w.abs().max(100.0));
                }
            }
        }
    }
    (err, px_err)
}

#[test]
fn world_joints_match_reference_in_f32() {
    for (name, kernels) in fixtures_on_every_path() {
        let (err, px_err) = world_error(name, fixture_model(name, kernels));
        assert!(
            err <= 1e-4,
            "{name} ({kernels}): world joints off by {err:.2e} m"
        );
        assert!(
            px_err <= 1e-4,
            "{name} ({kernels}): image joints off by {px_err:.2e} (relative)"
        );
    }
}

/// f16 and bf16 files of the same model: the rounding of the weights moves the world joints by
/// at most these many metres. Measured on the random-init fixtures (tiny, mmvr-small): f16 1.5 mm
/// and 5.5 mm, bf16 6.3 cm and 6.9 cm; bf16 keeps 8 mantissa bits, and random weights amplify
/// the rounding more than trained ones typically do. The bounds leave ~50% headroom.
const F16_WORLD_TOL: f64 = 8e-3;
const BF16_WORLD_TOL: f64 = 0.1;

#[test]
fn half_precision_files_stay_close_to_reference() {
    let dir = std::env::temp_dir().join(format!("raptr-half-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for name in FIXTURES {
        let (tensors, config) = common::fixture_tensors(name);
        for (dtype, tol) in [
            (candle_core::DType::F16, F16_WORLD_TOL),
            (candle_core::DType::BF16, BF16_WORLD_TOL),
        ] {
            let path = dir.join(format!("{name}-{dtype:?}.safetensors"));
            common::write_safetensors(&path, &tensors, dtype, Some(&config.to_json()));
            let wf = raptr::weights::WeightFile::read_safetensors(&path).unwrap();
            assert_eq!(wf.dtypes, [dtype]);
            let (err, _) = world_error(name, Model::from_weights(wf).unwrap());
            assert!(
                err <= tol,
                "{name} {dtype:?}: world joints off by {err:.4} m > {tol} m"
            );
            // The same with the tensors that set locations kept in f32 (a file of mixed dtypes,
            // as `export.py --keep-f32` writes): measured, it does not bound the error on these
            // random weights (mmvr-small bf16: 6.9 cm all half, 7.8 cm so; the backbone alone
            // in bf16 gives 6.1 cm); README.md, "Half precision".
            let mixed = dir.join(format!("{name}-{dtype:?}-mixed.safetensors"));
            let locations = [
                "sampling_offsets",
                "ref_pose_head",
                "pose_head",
                "joint_head",
                "query_embed",
            ];
            let keeps = |n: &str| locations.iter().any(|k| n.contains(k));
            let dtype_of = |n: &str| {
                if keeps(n) {
                    candle_core::DType::F32
                } else {
                    dtype
                }
            };
            common::write_safetensors_with(&mixed, &tensors, dtype_of, Some(&config.to_json()));
            let wf = raptr::weights::WeightFile::read_safetensors(&mixed).unwrap();
            assert_eq!(wf.dtypes, [candle_core::DType::F32, dtype]);
            let (mixed_err, _) = world_error(name, Model::from_weights(wf).unwrap());
            println!("{name} {dtype:?}: all half {err:.4} m, locations in f32 {mixed_err:.4} m");
            assert!(
                mixed_err <= tol,
                "{name} {dtype:?} (locations in f32): world joints off by {mixed_err:.4} m"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
