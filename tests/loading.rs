//! Weight files that do not match their config, broken files, bad inputs, and thread safety.

mod common;

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use common::{fixture_dir, fixture_tensors, golden, tensor, write_safetensors};
use raptr::weights::WeightFile;
use raptr::{Error, Model};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("raptr-loading-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn load_err(path: &std::path::Path) -> String {
    match WeightFile::read_safetensors(path).and_then(Model::from_weights) {
        Ok(_) => panic!("{} loaded", path.display()),
        Err(e) => e.to_string(),
    }
}

fn config_with(change: impl FnOnce(&mut serde_json::Value)) -> String {
    let (_, cfg) = fixture_tensors("tiny");
    let mut json: serde_json::Value = serde_json::from_str(&cfg.to_json()).unwrap();
    change(&mut json);
    json.to_string()
}

#[test]
fn every_offending_tensor_is_named() {
    let (mut tensors, cfg) = fixture_tensors("tiny");
    // Defects in the backbone and after it, which load on different threads.
    tensors.retain(|(n, _)| {
        n != "encoder.layers.0.norm1.weight" && n != "backbone.layer2.0.bn1.running_var"
    });
    tensors.push((
        "decoder.extra.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    ));
    let i = tensors
        .iter()
        .position(|(n, _)| n == "pose_decoder.class_head.weight")
        .unwrap();
    tensors[i].1 = Tensor::zeros((2, 32), DType::F32, &Device::Cpu).unwrap();
    let path = temp("offending.safetensors");
    write_safetensors(&path, &tensors, DType::F32, Some(&cfg.to_json()));
    let err = load_err(&path);
    assert!(
        err.contains("missing tensor encoder.layers.0.norm1.weight"),
        "{err}"
    );
    assert!(
        err.contains("unexpected tensor decoder.extra.weight"),
        "{err}"
    );
    assert!(
        err.contains("pose_decoder.class_head.weight: shape [2, 32], expected [1, 32]"),
        "{err}"
    );
    assert!(
        err.contains("missing tensor backbone.layer2.0.bn1.running_var"),
        "{err}"
    );
    // The same list, in the same order, however the threads ran.
    for _ in 0..4 {
        assert_eq!(load_err(&path), err);
    }
}

#[test]
fn weights_with_nan_or_infinity_are_refused() {
    let (mut tensors, cfg) = fixture_tensors("tiny");
    for (name, value) in [
        ("level_embed", f32::NAN),
        ("pose_decoder.class_head.bias", f32::INFINITY),
    ] {
        let i = tensors.iter().position(|(n, _)| n == name).unwrap();
        let t = &tensors[i].1;
        tensors[i].1 = Tensor::full(value, t.dims(), &Device::Cpu).unwrap();
    }
    let path = temp("nan.safetensors");
    write_safetensors(&path, &tensors, DType::F32, Some(&cfg.to_json()));
    let err = load_err(&path);
    assert!(err.contains("level_embed: holds NaN or infinity"), "{err}");
    assert!(
        err.contains("pose_decoder.class_head.bias: holds NaN or infinity"),
        "{err}"
    );
}

#[test]
fn a_config_that_does_not_fit_the_tensors_is_refused() {
    let (tensors, _) = fixture_tensors("tiny");
    let json = config_with(|c| {
        c["num_joints"] = 6.into();
        c["joint_names"].as_array_mut().unwrap().push("tail".into());
    });
    let path = temp("mismatch.safetensors");
    write_safetensors(&path, &tensors, DType::F32, Some(&json));
    let err = load_err(&path);
    assert!(
        err.contains("pose_decoder.ref_pose_head.weight: shape [15, 32], expected [18, 32]"),
        "{err}"
    );
}

#[test]
fn config_errors_name_the_key() {
    let (tensors, _) = fixture_tensors("tiny");
    let cases: Vec<(String, &str)> = vec![
        (
            config_with(|c| drop(c.as_object_mut().unwrap().remove("d_model"))),
            "missing field `d_model`",
        ),
        (
            config_with(|c| c["ver_shape"] = serde_json::json!([30, 40])),
            "differ in depth rows",
        ),
        (
            config_with(|c| c["num_heads"] = 3.into()),
            "`d_model` 32 is not a multiple of `num_heads` 3",
        ),
        (
            config_with(|c| c["num_levels"] = 4.into()),
            "`num_levels` is 4",
        ),
        (
            config_with(|c| c["enc_points"] = 0.into()),
            "`enc_points` must be positive",
        ),
        (
            config_with(|c| c["joint_names"] = serde_json::json!(["a"])),
            "`joint_names` has 1 names",
        ),
        (
            config_with(|c| c["colour"] = "red".into()),
            "unknown field `colour`",
        ),
        (
            config_with(|c| c["num_queries"] = 1_000_000_000u64.into()),
            "`num_queries` is 1000000000, more than the 1024 raptr accepts",
        ),
        (
            config_with(|c| c["hor_shape"] = serde_json::json!([32, 100000])),
            "`hor_shape[1]` is 100000, more than the 4096",
        ),
        (
            config_with(|c| {
                c["backbone_width"] = 512.into();
                c["d_model"] = 4096.into();
                c["ffn_dim"] = 16384.into();
                c["enc_layers"] = 32.into();
            }),
            "parameters, more than the 268435456 raptr accepts",
        ),
        (
            config_with(|c| c["d_model"] = "wide".into()),
            "invalid type: string \"wide\", expected usize",
        ),
        ("{\"num_frames\": 4,".to_string(), "invalid JSON"),
    ];
    for (i, (json, want)) in cases.into_iter().enumerate() {
        let path = temp(&format!("config-{i}.safetensors"));
        write_safetensors(&path, &tensors, DType::F32, Some(&json));
        let err = load_err(&path);
        assert!(err.contains(want), "case {i}: {err}");
        let named = format!("config: in {}", path.display());
        assert!(
            err.contains(&named),
            "case {i}: the weight file is not named: {err}"
        );
    }
}

#[test]
fn recording_days_select_their_preprocessing() {
    let day5 = serde_json::json!({"hor": {"log": true, "nan_fill": 17.2021, "mean": 17.2371, "std": 0.6942},
                                  "ver": {"log": true, "nan_fill": 16.162, "mean": 16.2571, "std": 0.3502}});
    let json = config_with(|c| c["preprocess_days"] = serde_json::json!({ "5": day5 }));
    let cfg = raptr::Config::from_json(&json).unwrap();
    assert_eq!(cfg.preprocess_for_day(Some(5)).unwrap().hor.mean, 17.2371);
    assert_eq!(cfg.preprocess_for_day(None).unwrap(), &cfg.preprocess);
    // A day the config has no statistics for is an error naming it, not another day's.
    let err = cfg.preprocess_for_day(Some(7)).unwrap_err().to_string();
    assert!(
        err.contains("recording day 7") && err.contains("days 5"),
        "{err}"
    );
    // Without per-day statistics every day takes the default.
    let plain = raptr::Config::from_json(&config_with(|_| {})).unwrap();
    assert_eq!(
        plain.preprocess_for_day(Some(7)).unwrap(),
        &plain.preprocess
    );
    let bad_key = config_with(|c| c["preprocess_days"] = serde_json::json!({ "five": day5 }));
    let err = raptr::Config::from_json(&bad_key).unwrap_err().to_string();
    assert!(err.contains("\"five\" is not a day number"), "{err}");
    let mut zero_std = day5.clone();
    zero_std["ver"]["std"] = 0.0.into();
    let bad = config_with(|c| c["preprocess_days"] = serde_json::json!({ "2": zero_std }));
    let err = raptr::Config::from_json(&bad).unwrap_err().to_string();
    assert!(err.contains("preprocess_days.2"), "{err}");
}

#[test]
fn broken_files_are_errors() {
    let (tensors, _) = fixture_tensors("tiny");
    let no_meta = temp("no-meta.safetensors");
    write_safetensors(&no_meta, &tensors, DType::F32, None);
    assert!(load_err(&no_meta).contains("no `raptr_config`"));

    let good = std::fs::read(fixture_dir("tiny").join("model.safetensors")).unwrap();
    let truncated = temp("truncated.safetensors");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    assert!(
        load_err(&truncated).contains("not a safetensors file"),
        "{}",
        load_err(&truncated)
    );

    let garbage = temp("garbage.safetensors");
    std::fs::write(&garbage, b"PK\x03\x04 this is not a weight file").unwrap();
    assert!(load_err(&garbage).contains("not a safetensors file"));

    let missing = temp("does-not-exist.safetensors");
    assert!(load_err(&missing).contains("does-not-exist.safetensors"));

    let f64_file = temp("f64.safetensors");
    let cfg = config_with(|_| {});
    write_safetensors(&f64_file, &tensors, DType::F64, Some(&cfg));
    assert!(
        load_err(&f64_file).contains("dtype F64"),
        "{}",
        load_err(&f64_file)
    );
}

#[test]
fn wrong_input_shapes_are_errors() {
    let zeros = |shape: (usize, usize, usize, usize)| {
        Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap()
    };
    // The forward pass of `hor`, `ver` must be an input error whose message holds `want`.
    let refused =
        |model: &Model, hor: &Tensor, ver: &Tensor, want: &str| match model.forward(hor, ver) {
            Err(Error::Input(msg)) => assert!(msg.contains(want), "{msg}"),
            other => panic!("{other:?}"),
        };
    let path = fixture_dir("tiny").join("model.safetensors");
    let model = Model::load(&path).unwrap();
    let ver = zeros((1, 4, 32, 40));
    refused(
        &model,
        &zeros((1, 3, 32, 48)),
        &ver,
        "`hor` has shape [1, 3, 32, 48], expected [B, 4, 32, 48]",
    );
    refused(
        &model,
        &zeros((1, 4, 32, 48)),
        &zeros((2, 4, 32, 40)),
        "batch sizes differ",
    );
    // A batch shared among two workers a sample at a time names the batch's shapes.
    let shared = Model::load_with(
        &path,
        &raptr::LoadOptions {
            threads: Some(2),
            ..Default::default()
        },
    )
    .unwrap();
    for (hor, ver, want) in [
        (
            (4, 4, 32, 47),
            (4, 4, 32, 40),
            "`hor` has shape [4, 4, 32, 47], expected [B, 4, 32, 48]",
        ),
        (
            (4, 4, 32, 48),
            (3, 4, 32, 40),
            "batch sizes differ: hor 4, ver 3",
        ),
    ] {
        refused(&shared, &zeros(hor), &zeros(ver), want);
    }
}

#[test]
fn one_model_serves_many_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Model>();
    assert_send_sync::<raptr::Estimator>();
    let model = Model::load(fixture_dir("mmvr-small").join("model.safetensors")).unwrap();
    let g = golden("mmvr-small");
    let (hor, ver) = (tensor(&g["pre.hor"]), tensor(&g["pre.ver"]));
    let want: Vec<f32> = model
        .forward(&hor, &ver)
        .unwrap()
        .joints
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|_| {
                s.spawn(|| {
                    model
                        .forward(&hor, &ver)
                        .unwrap()
                        .joints
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
            })
            .collect();
        for h in handles {
            assert_eq!(h.join().unwrap(), want);
        }
    });
}

#[test]
fn a_model_runs_on_its_own_pool_and_its_debug_has_no_weights() {
    let path = fixture_dir("mmvr-small").join("model.safetensors");
    let g = golden("mmvr-small");
    let (hor, ver) = (tensor(&g["pre.hor"]), tensor(&g["pre.ver"]));
    let joints = |model: &Model| -> Vec<f32> {
        let out = model.forward(&hor, &ver).unwrap();
        out.joints.flatten_all().unwrap().to_vec1().unwrap()
    };
    let global = Model::load(&path).unwrap();
    let own = |threads| raptr::LoadOptions {
        threads: Some(threads),
        ..Default::default()
    };
    let one = Model::load_with(&path, &own(1)).unwrap();
    let three = Model::load_with(&path, &own(3)).unwrap();
    assert_eq!(one.threads(), 1);
    assert_eq!(three.threads(), 3, "its own pool, whatever the process's");
    assert_eq!(joints(&one), joints(&global));
    assert_eq!(joints(&three), joints(&global));
    assert_eq!(one.clone().threads(), 1, "clones share the pool");
    match Model::load_with(&path, &own(0)) {
        Err(Error::Options(m)) => assert!(m.contains("at least 1"), "{m}"),
        other => panic!("{:?}", other.map(|_| ())),
    }
    let debug = format!("{one:?}");
    assert!(
        debug.len() < 4000,
        "Debug prints the config, not the weights: {} bytes",
        debug.len()
    );
    assert!(debug.contains("threads: 1"), "{debug}");
}

/// A safetensors file read through its memory map (f32 tensors left in the map, packed from
/// there) holds bit for bit the values of the same bytes copied out.
#[test]
fn mapped_tensors_hold_the_file_values() {
    let path = fixture_dir("tiny").join("model.safetensors");
    let mapped = WeightFile::read_safetensors(&path).unwrap();
    let copied = WeightFile::from_bytes(&std::fs::read(&path).unwrap(), &path).unwrap();
    assert_eq!(mapped.tensors.len(), copied.tensors.len());
    for (name, t) in &mapped.tensors {
        let bits = |t: &raptr::weights::StoredTensor| -> Vec<u32> {
            let t = t.to_tensor().unwrap().flatten_all().unwrap();
            t.to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect()
        };
        assert_eq!(t.dims(), copied.tensors[name].dims(), "{name}");
        assert_eq!(bits(t), bits(&copied.tensors[name]), "{name}");
    }
}
