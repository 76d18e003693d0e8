//! ONNX weight import: every export style of both PyTorch references gives the safetensors
//! model's outputs; broken and hostile files give errors that name the problem.
//!
//! The exports are `weights/fixtures/onnx/*.onnx.gz` (the `micro` preset, made by
//! `python weights/make_fixtures.py`), inflated here into a scratch folder.

#![cfg(feature = "onnx")]

mod common;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::{fixture_dir, max_abs_error, onnx_export, values};
use prost::Message;
use raptr::Model;

/// Largest joint or score difference allowed between an f32 export and the safetensors model
/// (and between an f16 export whose weights keep their names and the f16-rounded model).
const TOL: f64 = 1e-5;

/// The same for the dynamo exporter's f16 export: its optimiser folds the positions plus level
/// embeddings into one f16 constant, so `level_embed` comes back to within f16 rounding
/// (the `level_embed` read back differs from the f16 weights by up to 2^-10 of its values).
const TOL_FOLDED_F16: f64 = 2e-3;

/// Every export, with the tolerance it is held to and whether its weights are f16.
const EXPORTS: [(&str, f64, bool); 8] = [
    ("ref-dynamo", TOL, false),
    ("ref-dynamo-unoptimized", TOL, false),
    ("ref-torchscript", TOL, false),
    ("ref-torchscript-folded", TOL, false),
    ("ref-torchscript-f16", TOL, true),
    ("ref-dynamo-f16", TOL_FOLDED_F16, true),
    ("alt-dynamo", TOL, false),
    ("alt-torchscript-folded", TOL, false),
];

fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("raptr-onnx-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// An export inflated into the scratch folder.
fn export(name: &str) -> PathBuf {
    onnx_export(name, &scratch())
}

/// Deterministic heatmaps of the micro preset's shapes, batch 2.
fn inputs(model: &Model) -> (Tensor, Tensor) {
    let cfg = model.config();
    let map = |shape: [usize; 2], phase: f32| {
        let dims = (2, cfg.num_frames, shape[0], shape[1]);
        let n = dims.0 * dims.1 * dims.2 * dims.3;
        let data: Vec<f32> = (0..n)
            .map(|i| (i as f32 * 0.37 + phase).sin() * 1.5)
            .collect();
        Tensor::from_vec(data, dims, &Device::Cpu).unwrap()
    };
    (map(cfg.hor_shape, 0.0), map(cfg.ver_shape, 1.0))
}

fn outputs(model: &Model, hor: &Tensor, ver: &Tensor) -> (Vec<f64>, Vec<f64>) {
    let out = model.forward(hor, ver).unwrap();
    (values(&out.joints), values(&out.scores))
}

/// The micro model from safetensors, its tensors rounded to f16 when `half`.
fn reference(half: bool) -> Model {
    let mut wf = Model::read_weights(fixture_dir("onnx").join("model.safetensors")).unwrap();
    if half {
        for t in wf.tensors.values_mut() {
            *t = t
                .to_tensor()
                .and_then(|t| Ok(t.to_dtype(DType::F16)?.to_dtype(DType::F32)?))
                .unwrap()
                .into();
        }
    }
    Model::from_weights(wf).unwrap()
}

#[test]
fn every_export_style_of_both_references_matches_the_safetensors_model() {
    for (half, want_dtype) in [(false, DType::F32), (true, DType::F16)] {
        let reference = reference(half);
        let (hor, ver) = inputs(&reference);
        let (want_joints, want_scores) = outputs(&reference, &hor, &ver);
        for (name, tol, f16) in EXPORTS.iter().filter(|e| e.2 == half) {
            let path = export(name);
            let wf = Model::read_weights(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(wf.dtypes, [want_dtype], "{name}: the weights' stored dtype");
            assert_eq!(
                &wf.config,
                reference.config(),
                "{name}: config from metadata_props"
            );
            assert!(!wf.sources.is_empty(), "{name}: no provenance recorded");
            let model = Model::from_weights(wf).unwrap_or_else(|e| panic!("{name}: {e}"));
            let (joints, scores) = outputs(&model, &hor, &ver);
            let (err_j, _) = max_abs_error(&joints, &want_joints);
            let (err_s, _) = max_abs_error(&scores, &want_scores);
            assert!(
                err_j <= *tol && err_s <= *tol,
                "{name} (f16: {f16}): joints off by {err_j:.2e}, scores by {err_s:.2e} (tolerance {tol:.0e})"
            );
        }
    }
}

/// The exports whose folds depend on the torch that made them (`python weights/make_fixtures.py
/// --only onnx-torch`, under each torch): `STEM-torchVERSION.onnx.gz`, with PyTorch's inputs and
/// outputs in `torchVERSION.outputs.npz`. `variant-*`: the third reference
/// (`weights/raptr_ref_variant.py`) in every style at batch 2; `ref-dynamo-wide`: `raptr_ref`
/// with MMVR's map size at batch 1 (torch's optimiser then folds positions level by level).
const TORCH_EXPORTS: [&str; 5] = [
    "variant-dynamo",
    "variant-dynamo-unoptimized",
    "variant-torchscript",
    "variant-torchscript-folded",
    "ref-dynamo-wide",
];
const TORCHES: [&str; 2] = ["2.15", "2.16"];

#[test]
fn exports_by_each_torch_give_the_outputs_pytorch_gave() {
    for torch in TORCHES {
        let saved =
            common::npz_arrays(&fixture_dir("onnx").join(format!("torch{torch}.outputs.npz")));
        for stem in TORCH_EXPORTS {
            let name = format!("{stem}-torch{torch}");
            let wf = Model::read_weights(export(&name)).unwrap_or_else(|e| panic!("{name}: {e}"));
            let model = Model::from_weights(wf).unwrap_or_else(|e| panic!("{name}: {e}"));
            let input = |key: &str| common::tensor(&saved[&format!("{stem}.{key}")]);
            let out = model.forward(&input("hor"), &input("ver")).unwrap();
            for (what, got) in [("joints", &out.joints), ("scores", &out.scores)] {
                let want = &saved[&format!("{stem}.{what}")];
                assert_eq!(got.dims(), want.shape(), "{name}: {what}' shape");
                let want: Vec<f64> = want.iter().copied().collect();
                let (err, _) = max_abs_error(&values(got), &want);
                assert!(
                    err <= TOL,
                    "{name}: {what} off PyTorch's by {err:.2e} (tolerance {TOL:.0e})"
                );
            }
        }
    }
}

#[test]
fn folded_forms_are_read_back_not_made_up() {
    // TorchScript's constant folding puts BatchNorm into the convolutions: the convolution's
    // folded bias is used, and no BatchNorm tensor appears.
    let folded = Model::read_weights(export("ref-torchscript-folded")).unwrap();
    assert!(folded.tensors.contains_key("backbone.conv1.bias"));
    assert!(!folded.tensors.keys().any(|k| k.contains(".bn")));
    let source = &folded.sources["backbone.conv1.bias"];
    assert!(source.contains("BatchNorm folded in"), "{source}");
    // q, k and v blocks are told apart by data flow.
    let source = &folded.sources["pose_decoder.layers.0.self_attn.in_proj_weight"];
    assert!(source.contains("told apart by their data flow"), "{source}");

    // The dynamo optimiser folds what depends on weights alone; what cannot be split back
    // (ref_pose_head applied to the query positions) is kept as its product.
    let dynamo = Model::read_weights(export("ref-dynamo")).unwrap();
    assert!(dynamo.sources["level_embed"].contains("less the contract's sine positions"));
    assert!(dynamo
        .tensors
        .contains_key("pose_decoder.initial_reference_logits"));
    assert!(!dynamo
        .tensors
        .contains_key("pose_decoder.ref_pose_head.weight"));
    // The second reference writes the pose decoder's self-attention out, and the optimiser
    // folds the whole first self-attention into its result.
    let alt = Model::read_weights(export("alt-dynamo")).unwrap();
    assert!(alt
        .tensors
        .contains_key("pose_decoder.layers.0.self_attn_residual"));
    assert!(alt.tensors.contains_key("pose_decoder.query_pos"));
}

/// Writes a copy of the folded TorchScript fixture after `edit`.
fn edited(name: &str, edit: impl FnOnce(&mut candle_onnx::onnx::ModelProto)) -> PathBuf {
    edited_export("ref-torchscript-folded", name, edit)
}

/// Writes a copy of export `source` after `edit`, beside its external data.
fn edited_export(
    source: &str,
    name: &str,
    edit: impl FnOnce(&mut candle_onnx::onnx::ModelProto),
) -> PathBuf {
    let mut model = candle_onnx::read_file(export(source)).unwrap();
    edit(&mut model);
    let path = scratch().join(name);
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    path
}

/// The f32 values of initializer `t` of the export `source` (inline or in its external data).
fn float_values(source: &str, t: &candle_onnx::onnx::TensorProto) -> Vec<f32> {
    let entry = |key: &str| {
        t.external_data
            .iter()
            .find(|e| e.key == key)
            .map(|e| e.value.clone())
    };
    let bytes = match entry("location") {
        Some(location) => {
            let data = std::fs::read(scratch().join(location)).unwrap();
            let offset: usize = entry("offset").map_or(0, |o| o.parse().unwrap());
            let length: usize = entry("length").unwrap().parse().unwrap();
            data[offset..offset + length].to_vec()
        }
        None if !t.raw_data.is_empty() => t.raw_data.clone(),
        None => return t.float_data.clone(),
    };
    assert_eq!(t.data_type, 1, "{source}: {} is not f32", t.name);
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// Initializer `t` now holds `values` inline.
fn set_values(t: &mut candle_onnx::onnx::TensorProto, values: &[f32]) {
    t.raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    t.float_data.clear();
    t.external_data.clear();
    t.data_location = 0;
}

/// Export `source` copied into folder `out` of the scratch folder, byte for byte but for the
/// values of initializer `name` in its external data, after `change`. (Re-encoding the model
/// would drop the node metadata that holds the dynamo exporter's scopes.)
fn change_external(source: &str, out: &str, name: &str, change: impl Fn(&mut [f32])) -> PathBuf {
    let path = export(source);
    let model = candle_onnx::read_file(&path).unwrap();
    let t = model
        .graph
        .as_ref()
        .unwrap()
        .initializer
        .iter()
        .find(|t| t.name == name)
        .unwrap();
    let entry = |key: &str| &t.external_data.iter().find(|e| e.key == key).unwrap().value;
    let offset: usize = entry("offset").parse().unwrap();
    let mut values = float_values(source, t);
    change(&mut values);
    let mut data = std::fs::read(scratch().join(entry("location"))).unwrap();
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    data[offset..offset + bytes.len()].copy_from_slice(&bytes);
    let dir = scratch().join(out);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(entry("location")), data).unwrap();
    let copy = dir.join(path.file_name().unwrap());
    std::fs::copy(&path, &copy).unwrap();
    copy
}

#[test]
fn folded_constants_are_verified_against_the_contract() {
    // A view's folded positions that are not sine positions plus one vector per level are an
    // error (running the contract's would compute something else), naming what was tried.
    let source = "variant-dynamo-torch2.16";
    for positions in ["expand_6", "expand_20"] {
        // One value off, in both of its batch copies.
        let broken = change_external(source, positions, positions, |v| {
            let copy = v.len() / 2;
            v[40] += 0.3;
            v[copy + 40] += 0.3;
        });
        let e = err(&broken);
        let tried = format!(
            "initializer {positions} [2, 28, 32] is where a view's positions go, but is not the \
             contract's sine positions plus one vector per level: not the positions of the \
             horizontal view's levels (its remainder varies by 2.9e-1)"
        );
        assert!(e.contains(&tried), "{e}");
    }

    // Two constants that give one row of level_embed different values: an error naming both.
    let source = "ref-dynamo-wide-torch2.16";
    let wf = Model::read_weights(export(source)).unwrap();
    let rows = wf.sources["level_embed"].clone();
    assert!(
        rows.contains("row 0 of level_embed, added to that level's sine positions"),
        "{rows}"
    );
    assert!(rows.contains("level 1 of the horizontal view"), "{rows}");
    let shifted = change_external(source, "row-off", "add_28", |v| {
        v.iter_mut().for_each(|x| *x += 0.5)
    });
    let e = err(&shifted);
    assert!(
        e.contains("level_embed: initializers add_11 and add_28 give row 1 different values"),
        "{e}"
    );
}

#[test]
fn initial_references_are_read_after_the_sigmoid_too() {
    // ref-dynamo holds the initial references' logits (`log`); the same export with the
    // references after the sigmoid, and the inverse sigmoid written out, gives them back.
    let source = "ref-dynamo";
    let want = Model::read_weights(export(source)).unwrap();
    let logits = values(
        &want.tensors["pose_decoder.initial_reference_logits"]
            .to_tensor()
            .unwrap(),
    );
    let path = edited_export(source, "sigmoid-refs.onnx", |m| {
        use candle_onnx::onnx::NodeProto;
        let t = initializer(m, |t| t.name == "log");
        let sigmoid: Vec<f32> = logits
            .iter()
            .map(|&l| (1.0 / (1.0 + (-l).exp())) as f32)
            .collect();
        set_values(t, &sigmoid);
        t.name = "refs".into();
        let mut one = t.clone();
        one.name = "one".into();
        one.dims.clear();
        set_values(&mut one, &[1.0]);
        let graph = m.graph.as_mut().unwrap();
        graph.initializer.push(one);
        let node = |op: &str, inputs: &[&str], output: &str| NodeProto {
            op_type: op.into(),
            name: format!("inverse_sigmoid_{output}"),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            ..Default::default()
        };
        let inverse = [
            node("Sub", &["one", "refs"], "one_minus"),
            node("Div", &["refs", "one_minus"], "ratio"),
            node("Log", &["ratio"], "log"),
        ];
        graph.node.splice(0..0, inverse);
    });
    let got = Model::read_weights(&path).unwrap_or_else(|e| panic!("{e}"));
    let source = &got.sources["pose_decoder.initial_reference_logits"];
    assert!(
        source.contains("refs") && source.contains("sigmoid(ref_pose_head"),
        "{source}"
    );
    let read = values(
        &got.tensors["pose_decoder.initial_reference_logits"]
            .to_tensor()
            .unwrap(),
    );
    let (gap, _) = max_abs_error(&read, &logits);
    assert!(gap <= 1e-4, "logits read back off by {gap:.2e}");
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
    Model::load(path)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_else(|| panic!("{} loaded", path.display()))
}

#[test]
fn broken_onnx_files_are_errors() {
    let bytes = std::fs::read(export("ref-torchscript")).unwrap();
    let truncated = scratch().join("truncated.onnx");
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    assert!(
        err(&truncated).contains("not an ONNX (protobuf) model"),
        "{}",
        err(&truncated)
    );

    let text = scratch().join("text.onnx");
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
    // A file that does not map names the exporter that wrote it.
    let named = edited("named.onnx", |m| {
        m.producer_name = "pytorch".into();
        m.producer_version = "2.16.0".into();
        m.graph
            .as_mut()
            .unwrap()
            .initializer
            .retain(|t| t.name != "encoder.layers.0.norm1.weight");
        m.metadata_props
            .push(candle_onnx::onnx::StringStringEntryProto {
                key: "torch_version".into(),
                value: "2.16.0+cpu".into(),
            });
    });
    let e = err(&named);
    assert!(
        e.contains("exported by pytorch 2.16.0, torch 2.16.0+cpu (opset"),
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
        initializer(m, |t| t.name == "encoder.layers.0.norm1.weight")
            .raw_data
            .truncate(8);
    });
    assert!(
        err(&short).contains("bytes of data for shape"),
        "{}",
        err(&short)
    );

    // A named initializer and one the data flow resolves, both claiming one tensor with other
    // values: an error naming both, not one silently kept.
    let collision = edited("collision.onnx", |m| {
        let graph = m.graph.as_mut().unwrap();
        let mut duplicate = graph
            .initializer
            .iter()
            .find(|t| t.name == "encoder.layers.0.norm1.weight")
            .unwrap()
            .clone();
        duplicate.name = "encoder.layers.0.linear1.weight".into();
        duplicate.dims = vec![32, 32];
        duplicate.raw_data = vec![0; 32 * 32 * 4];
        graph.initializer.push(duplicate);
    });
    let e = err(&collision);
    assert!(
        e.contains("encoder.layers.0.linear1.weight: initializers encoder.layers.0.linear1.weight and onnx::")
            && e.contains("with different values"),
        "{e}"
    );

    let huge = edited("huge.onnx", |m| {
        initializer(m, |t| t.name == "encoder.layers.0.norm1.weight").dims = vec![1 << 40, 1 << 40];
    });
    assert!(err(&huge).contains("dims overflow"), "{}", err(&huge));

    // An initializer without values, whatever its dimensions, is no weight (and no hang).
    let empty = edited("empty.onnx", |m| {
        let t = initializer(m, |t| t.name == "encoder.layers.0.norm1.weight");
        t.dims = vec![1 << 40, 0, 5];
        t.raw_data.clear();
    });
    let e = err(&empty);
    assert!(
        e.contains("missing tensor encoder.layers.0.norm1.weight"),
        "{e}"
    );

    // Hostile graphs: a value computed twice is refused; a Reshape whose target overflows or
    // does not hold the values, and an Unsqueeze of a million axes, are not layout steps.
    let twice = edited("twice.onnx", |m| {
        let graph = m.graph.as_mut().unwrap();
        let copy = graph.node[3].clone();
        graph.node.push(copy);
    });
    assert!(err(&twice).contains("computes value"), "{}", err(&twice));
    for (name, target) in [
        ("overflow.onnx", vec![-1i64, 1 << 33, 1 << 33]),
        (
            "wrapping.onnx",
            vec![
                (1 << 32) + 1,
                (1 << 32) - 1,
                (1 << 32) + 1,
                (1 << 32) - 1,
                32,
            ],
        ),
        ("unsqueeze.onnx", vec![0; 1_000_000]),
    ] {
        let hostile = edited(name, |m| {
            let graph = m.graph.as_mut().unwrap();
            let op = if name == "unsqueeze.onnx" {
                "Unsqueeze"
            } else {
                "Reshape"
            };
            graph.initializer.push(candle_onnx::onnx::TensorProto {
                name: "hostile_shape".into(),
                data_type: 7,
                dims: vec![target.len() as i64],
                int64_data: target.clone(),
                ..Default::default()
            });
            let mut node = candle_onnx::onnx::NodeProto {
                op_type: op.into(),
                name: "/hostile".into(),
                input: vec![
                    "encoder.layers.0.norm1.weight".into(),
                    "hostile_shape".into(),
                ],
                output: vec!["hostile_out".into()],
                ..Default::default()
            };
            if op == "Unsqueeze" {
                node.input.truncate(1);
                node.attribute.push(candle_onnx::onnx::AttributeProto {
                    name: "axes".into(),
                    ints: target.clone(),
                    ..Default::default()
                });
            }
            graph.node.push(node);
        });
        // The norm's scale still resolves through its real use; the model loads.
        assert!(
            Model::load(&hostile).is_ok(),
            "{name}: {:?}",
            Model::load(&hostile).err()
        );
    }

    let no_config = edited("no-config.onnx", |m| m.metadata_props.clear());
    // (A scratch folder left by an earlier run of the same process id may hold the sidecar.)
    let _ = std::fs::remove_file(no_config.with_extension("json"));
    assert!(err(&no_config).contains("no config"), "{}", err(&no_config));
    // ... unless a sidecar JSON sits next to the file.
    let cfg = reference(false).config().to_json();
    std::fs::write(no_config.with_extension("json"), cfg).unwrap();
    assert!(Model::load(&no_config).is_ok());

    let hostile = edited("hostile-config.onnx", |m| {
        let entry = m
            .metadata_props
            .iter_mut()
            .find(|e| e.key == "raptr_config")
            .unwrap();
        let mut cfg: serde_json::Value = serde_json::from_str(&entry.value).unwrap();
        cfg["num_queries"] = 1_000_000_000u64.into();
        entry.value = cfg.to_string();
    });
    let e = err(&hostile);
    assert!(e.contains("`num_queries` is 1000000000, more than"), "{e}");
}

#[test]
fn external_data_stays_in_the_models_folder() {
    let model = export("ref-dynamo");
    let data = PathBuf::from(format!("{}.data", model.display()));
    let with_location = |name: &str, location: &str| -> PathBuf {
        let mut m = candle_onnx::read_file(&model).unwrap();
        for t in &mut m.graph.as_mut().unwrap().initializer {
            for e in &mut t.external_data {
                if e.key == "location" {
                    e.value = location.to_string();
                }
            }
        }
        let path = scratch().join(name);
        std::fs::write(&path, m.encode_to_vec()).unwrap();
        path
    };
    for location in ["../escape.data", "/etc/passwd", "sub/../../x.data"] {
        let e = err(&with_location("escape.onnx", location));
        assert!(
            e.contains("not a plain relative path inside the model's directory"),
            "{location}: {e}"
        );
    }
    let e = err(&with_location("absent.onnx", "absent.onnx.data"));
    assert!(e.contains("absent.onnx.data"), "{e}");
    // A data file cut short is an error naming the bytes, not a read past its end.
    let short = scratch().join("short-data.onnx");
    std::fs::copy(&model, &short).unwrap();
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(scratch().join("short.data"), &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&with_location("short-data.onnx", "short.data"));
    assert!(e.contains("past its end"), "{e}");
}
