//! ONNX weight import: both export styles give the safetensors model's outputs; broken files
//! give errors that name the problem.

#![cfg(feature = "onnx")]

mod common;

use std::path::{Path, PathBuf};

use common::{fixture_dir, golden, max_abs_error, tensor, values};
use prost::Message;
use raptr::Model;

/// Largest joint or score difference allowed between the ONNX- and safetensors-loaded models.
const TOL: f64 = 1e-5;

fn outputs(model: &Model) -> (Vec<f64>, Vec<f64>) {
    let g = golden("tiny");
    let out = model
        .forward(&tensor(&g["pre.hor"]), &tensor(&g["pre.ver"]))
        .unwrap();
    (values(&out.joints), values(&out.scores))
}

/// Loads an ONNX file the way embedders do: `Model::load` picks the reader by extension.
fn load(path: &Path) -> raptr::Result<Model> {
    Model::load(path)
}

#[test]
fn both_export_styles_match_the_safetensors_model() {
    let reference = Model::load(fixture_dir("tiny").join("model.safetensors")).unwrap();
    let (want_joints, want_scores) = outputs(&reference);
    for file in ["model.onnx", "model-folded.onnx"] {
        let model = load(&fixture_dir("tiny").join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(
            model.config(),
            reference.config(),
            "{file}: config from metadata_props"
        );
        let (joints, scores) = outputs(&model);
        let (err_j, _) = max_abs_error(&joints, &want_joints);
        let (err_s, _) = max_abs_error(&scores, &want_scores);
        assert!(
            err_j <= TOL && err_s <= TOL,
            "{file}: joints off by {err_j:.2e}, scores by {err_s:.2e}"
        );
    }
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("raptr-onnx-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Writes a copy of the folded fixture after `edit`.
fn edited(name: &str, edit: impl FnOnce(&mut candle_onnx::onnx::ModelProto)) -> PathBuf {
    let mut model = candle_onnx::read_file(fixture_dir("tiny").join("model-folded.onnx")).unwrap();
    edit(&mut model);
    let path = temp(name);
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    path
}

/// The first initializer of `m` that `pick` selects.
fn initializer(
    m: &mut candle_onnx::onnx::ModelProto,
    pick: impl Fn(&candle_onnx::onnx::TensorProto) -> bool,
) -> &mut candle_onnx::onnx::TensorProto {
    let graph = m.graph.as_mut().unwrap();
    graph.initializer.iter_mut().find(|t| pick(t)).unwrap()
}

fn err(path: &Path) -> String {
    load(path)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_else(|| panic!("{} loaded", path.display()))
}

#[test]
fn broken_onnx_files_are_errors() {
    let bytes = std::fs::read(fixture_dir("tiny").join("model.onnx")).unwrap();
    let truncated = temp("truncated.onnx");
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    assert!(
        err(&truncated).contains("not an ONNX (protobuf) model"),
        "{}",
        err(&truncated)
    );

    let text = temp("text.onnx");
    std::fs::write(&text, "this is not protobuf at all, just words\n").unwrap();
    assert!(
        err(&text).contains("not an ONNX (protobuf) model"),
        "{}",
        err(&text)
    );

    let missing = edited("missing.onnx", |m| {
        m.graph
            .as_mut()
            .unwrap()
            .initializer
            .retain(|t| t.name != "encoder.layers.0.norm1.weight")
    });
    let e = err(&missing);
    assert!(
        e.contains("missing tensor encoder.layers.0.norm1.weight"),
        "{e}"
    );

    let reshaped = edited("reshaped.onnx", |m| {
        initializer(m, |t| t.name == "pose_decoder.class_head.bias").dims = vec![1, 1];
    });
    let e = err(&reshaped);
    assert!(
        e.contains("pose_decoder.class_head.bias: shape [1, 1], expected [1]"),
        "{e}"
    );

    let short = edited("short.onnx", |m| {
        initializer(m, |t| t.name == "level_embed" || t.dims == [1, 3, 32])
            .raw_data
            .truncate(8);
    });
    assert!(
        err(&short).contains("bytes of data for shape"),
        "{}",
        err(&short)
    );

    let no_config = edited("no-config.onnx", |m| m.metadata_props.clear());
    assert!(err(&no_config).contains("no config"), "{}", err(&no_config));
    // ... unless a sidecar JSON sits next to the file.
    let cfg = Model::load(fixture_dir("tiny").join("model.safetensors"))
        .unwrap()
        .config()
        .to_json();
    std::fs::write(no_config.with_extension("json"), cfg).unwrap();
    assert!(load(&no_config).is_ok());
}
