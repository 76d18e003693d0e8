//! Helpers shared by the integration tests: the golden fixtures and comparisons.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::fs::File;
use std::path::PathBuf;

use ndarray::ArrayD;
use ndarray_npy::NpzReader;

/// `weights/fixtures/<name>`.
pub fn fixture_dir(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("weights/fixtures")
        .join(name)
}

/// Every array of a fixture's `golden.npz`, as f64.
pub fn golden(name: &str) -> BTreeMap<String, ArrayD<f64>> {
    let path = fixture_dir(name).join("golden.npz");
    let mut npz = NpzReader::new(File::open(&path).expect("golden.npz")).expect("a readable npz");
    let mut out = BTreeMap::new();
    for key in npz.names().expect("npz names") {
        let key = key.trim_end_matches(".npy").to_string();
        let arr: ArrayD<f64> = match npz.by_name::<ndarray::OwnedRepr<f64>, ndarray::IxDyn>(&key) {
            Ok(a) => a,
            Err(_) => npz
                .by_name::<ndarray::OwnedRepr<f32>, ndarray::IxDyn>(&key)
                .expect("f32 or f64 array")
                .mapv(f64::from),
        };
        out.insert(key, arr);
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
