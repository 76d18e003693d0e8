//! Parity with the PyTorch reference: every stage of every golden fixture, in f32.

mod common;

use common::{fixture_dir, golden, max_abs_error, tensor, values};
use raptr::Model;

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
        let model = Model::load(&fixture_dir(name).join("model.safetensors")).unwrap();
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

#[test]
fn every_stage_matches_reference() {
    for name in FIXTURES {
        let g = golden(name);
        let model = Model::load(&fixture_dir(name).join("model.safetensors")).unwrap();
        let (_, stages) = model
            .forward_with_stages(&tensor(&g["pre.hor"]), &tensor(&g["pre.ver"]))
            .unwrap();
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
}
