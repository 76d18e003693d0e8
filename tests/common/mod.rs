//! Helpers shared by the integration tests: the golden fixtures and comparisons.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use ndarray::ArrayD;

/// The kernel paths to test: the one `RAPTR_KERNELS` names, else every path this CPU runs.
pub fn kernel_paths() -> impl Iterator<Item = raptr::KernelPath> {
    let paths = match std::env::var(raptr::KERNELS_VAR) {
        Ok(name) if !name.is_empty() => vec![raptr::KernelPath::from_name(&name).unwrap()],
        _ => raptr::KernelPath::available(),
    };
    paths.into_iter()
}

/// `weights/fixtures/<name>`.
pub fn fixture_dir(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("weights/fixtures")
        .join(name)
}

/// `weights/fixtures/onnx/NAME.onnx.gz` (and its external data `NAME.onnx.data.gz`, if any),
/// inflated into `dir`: the path of the model there.
pub fn onnx_export(name: &str, dir: &std::path::Path) -> PathBuf {
    use std::io::Read;
    let inflate = |file: &str| -> Option<PathBuf> {
        let raw = std::fs::read(fixture_dir("onnx").join(format!("{file}.gz"))).ok()?;
        let mut bytes = Vec::new();
        flate2::read::GzDecoder::new(raw.as_slice())
            .read_to_end(&mut bytes)
            .unwrap();
        // Written aside and renamed: tests running at once may inflate the same export, and a
        // reader must never see a half-written file.
        let out = dir.join(file);
        let part = dir.join(format!("{file}.{:?}.part", std::thread::current().id()));
        std::fs::write(&part, bytes).unwrap();
        std::fs::rename(&part, &out).unwrap();
        Some(out)
    };
    inflate(&format!("{name}.onnx.data"));
    inflate(&format!("{name}.onnx")).unwrap_or_else(|| panic!("no ONNX fixture {name}"))
}

/// Every array of a fixture's `golden.npz`, as f64.
pub fn golden(name: &str) -> BTreeMap<String, ArrayD<f64>> {
    npz_arrays(&fixture_dir(name).join("golden.npz"))
}

/// Every array of an `.npz` fixture (f64, f32 or bool), as f64.
pub fn npz_arrays(path: &std::path::Path) -> BTreeMap<String, ArrayD<f64>> {
    let mut npz =
        npyz::npz::NpzArchive::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let names: Vec<String> = npz.array_names().map(str::to_string).collect();
    let mut out = BTreeMap::new();
    for key in names {
        let npy = npz.by_name(&key).unwrap().unwrap();
        let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
        let data: Vec<f64> = match npy.dtype().descr().trim_matches('\'') {
            "<f8" => npy.into_vec::<f64>().unwrap(),
            "<f4" => npy
                .into_vec::<f32>()
                .unwrap()
                .into_iter()
                .map(f64::from)
                .collect(),
            "|b1" => npy
                .into_vec::<bool>()
                .unwrap()
                .into_iter()
                .map(|b| b as u8 as f64)
                .collect(),
            other => panic!("{key}: unexpected dtype {other}"),
        };
        out.insert(key, ArrayD::from_shape_vec(shape, data).unwrap());
    }
    out
}

/// The array as an f32 candle tensor.
pub fn tensor(a: &ArrayD<f64>) -> candle_core::Tensor {
    let data: Vec<f32> = a.iter().map(|&x| x as f32).collect();
    candle_core::Tensor::from_vec(data, a.shape(), &candle_core::Device::Cpu).unwrap()
}

/// Largest absolute difference between `got` and `want`, and the largest |want|.
pub fn max_abs_error(got: &[f64], want: &[f64]) -> (f64, f64) {
    assert_eq!(got.len(), want.len(), "lengths differ");
    let err = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let scale = want.iter().map(|x| x.abs()).fold(0.0, f64::max);
    (err, scale)
}

/// The tensor's values as f64.
pub fn values(t: &candle_core::Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(candle_core::DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Writes `tensors` (converted to `dtype`) as a safetensors file with `config` in the header.
pub fn write_safetensors(
    path: &std::path::Path,
    tensors: &[(String, candle_core::Tensor)],
    dtype: candle_core::DType,
    config: Option<&str>,
) {
    write_safetensors_with(path, tensors, |_| dtype, config);
}

/// Writes `tensors`, each converted to `dtype_of(name)`, as a safetensors file with `config`.
pub fn write_safetensors_with(
    path: &std::path::Path,
    tensors: &[(String, candle_core::Tensor)],
    dtype_of: impl Fn(&str) -> candle_core::DType,
    config: Option<&str>,
) {
    use safetensors::tensor::TensorView;
    let st_dtype = |dtype| match dtype {
        candle_core::DType::F32 => safetensors::Dtype::F32,
        candle_core::DType::F16 => safetensors::Dtype::F16,
        candle_core::DType::BF16 => safetensors::Dtype::BF16,
        candle_core::DType::F64 => safetensors::Dtype::F64,
        other => panic!("unsupported {other:?}"),
    };
    let bytes: Vec<(String, Vec<usize>, Vec<u8>, safetensors::Dtype)> = tensors
        .iter()
        .map(|(name, t)| {
            let dtype = dtype_of(name);
            let t = t.to_dtype(dtype).unwrap().flatten_all().unwrap();
            let raw = match dtype {
                candle_core::DType::F32 => t
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                candle_core::DType::F64 => t
                    .to_vec1::<f64>()
                    .unwrap()
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                candle_core::DType::F16 => t
                    .to_vec1::<half::f16>()
                    .unwrap()
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                _ => t
                    .to_vec1::<half::bf16>()
                    .unwrap()
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            };
            (
                name.clone(),
                tensor_dims(tensors, name),
                raw,
                st_dtype(dtype),
            )
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, shape, raw, dtype)| {
            (
                n.clone(),
                TensorView::new(*dtype, shape.clone(), raw).unwrap(),
            )
        })
        .collect();
    let meta = config
        .map(|c| std::collections::HashMap::from([("raptr_config".to_string(), c.to_string())]));
    safetensors::tensor::serialize_to_file(views, meta, path).unwrap();
}

fn tensor_dims(tensors: &[(String, candle_core::Tensor)], name: &str) -> Vec<usize> {
    tensors
        .iter()
        .find(|(n, _)| n == name)
        .unwrap()
        .1
        .dims()
        .to_vec()
}

/// The tensors and config of a fixture's f32 weight file, sorted by name.
pub fn fixture_tensors(name: &str) -> (Vec<(String, candle_core::Tensor)>, raptr::Config) {
    let wf =
        raptr::weights::WeightFile::read_safetensors(fixture_dir(name).join("model.safetensors"))
            .unwrap();
    let mut tensors: Vec<_> = wf
        .tensors
        .into_iter()
        .map(|(name, t)| (name, t.to_tensor().unwrap()))
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    (tensors, wf.config)
}

/// A fresh folder per test (`group` and `test` name it).
pub fn scratch(group: &str, test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("raptr-{group}-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs the `raptr-infer` binary.
pub fn run(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
        .args(args)
        .output()
        .expect("the binary runs")
}

/// Runs the `raptr-infer` binary, which must succeed; its standard output.
#[allow(dead_code)] // not every test file that shares this module runs the binary
pub fn run_ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}
