//! raptr's own labelled dataset layout (what `raptr-infer synth` writes and `eval` reads):
//!
//! ```text
//! DIR/dataset.json   {"format": "raptr-dataset", "samples": N, "num_frames": T,
//!                     "hor_shape": [D, W], "ver_shape": [D, H], "joint_names": [...],
//!                     "calibration": {...}}
//! DIR/00000.npz ...  hor [T, D, W], ver [T, D, H] raw power (f32);
//!                    joints [n, K, 3] metric radar coordinates (m, f32);
//!                    keypoints [n, K, 3] image (u, v, visible) when the calibration has a camera
//! ```

use std::path::{Path, PathBuf};

use npyz::WriterBuilder;
use serde::{Deserialize, Serialize};

use crate::coords::Calibration;
use crate::error::{require_file, Error, Result};
use crate::input::read_float_array;

/// The `format` value of `dataset.json`.
pub const FORMAT: &str = "raptr-dataset";

/// `dataset.json`: what the samples hold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetInfo {
    /// Always [`FORMAT`].
    pub format: String,
    /// Number of samples, `00000.npz` to `N-1`.
    pub samples: usize,
    /// Frames per sample.
    pub num_frames: usize,
    /// Horizontal map `[D, W]`.
    pub hor_shape: [usize; 2],
    /// Vertical map `[D, H]`.
    pub ver_shape: [usize; 2],
    /// Joint names, in label order.
    pub joint_names: Vec<String>,
    /// The calibration the labels were made with.
    pub calibration: Calibration,
}

/// The labels of one sample.
#[derive(Clone, Debug, PartialEq)]
pub struct Labels {
    /// Per person, K joints in metric radar coordinates.
    pub joints: Vec<Vec<[f64; 3]>>,
    /// Per person, K image keypoints `(u, v, visible)`; empty without a camera.
    pub keypoints: Vec<Vec<[f64; 3]>>,
}

/// A dataset folder in raptr's layout.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    /// Its `dataset.json`.
    pub info: DatasetInfo,
}

impl Dataset {
    /// Opens a dataset folder.
    pub fn open(dir: &Path) -> Result<Self> {
        let meta = dir.join("dataset.json");
        require_file(&meta)?;
        let text = std::fs::read_to_string(&meta).map_err(|source| Error::Io {
            path: meta.clone(),
            source,
        })?;
        let info: DatasetInfo = serde_json::from_str(&text)
            .map_err(|e| Error::Input(format!("{}: {e}", meta.display())))?;
        if info.format != FORMAT {
            return Err(Error::Input(format!(
                "{}: format {:?}, expected {FORMAT:?}",
                meta.display(),
                info.format
            )));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            info,
        })
    }

    /// The file of sample `index`.
    pub fn sample_path(&self, index: usize) -> PathBuf {
        self.dir.join(format!("{index:05}.npz"))
    }

    /// The labels of sample `index`.
    pub fn labels(&self, index: usize) -> Result<Labels> {
        let path = self.sample_path(index);
        require_file(&path)?;
        let fail = |m: String| Error::Input(format!("{}: {m}", path.display()));
        let mut npz = npyz::npz::NpzArchive::open(&path)
            .map_err(|e| fail(format!("not a readable .npz: {e}")))?;
        let k = self.info.joint_names.len();
        let people = |shape: &[usize]| match *shape {
            [_, kk, 3] if kk == k => Ok(()),
            _ => Err(format!("has shape {shape:?}, expected [n, {k}, 3]")),
        };
        let (shape, joints) = read_float_array(&mut npz, "joints", people).map_err(fail)?;
        let group = |data: &[f32]| -> Vec<Vec<[f64; 3]>> {
            data.chunks(3 * k)
                .map(|p| {
                    p.chunks(3)
                        .map(|j| [j[0] as f64, j[1] as f64, j[2] as f64])
                        .collect()
                })
                .collect()
        };
        let joints = group(&joints);
        let keypoints = if npz.array_names().any(|n| n == "keypoints") {
            let (kshape, kp) = read_float_array(&mut npz, "keypoints", people).map_err(fail)?;
            if kshape[0] != shape[0] {
                return Err(fail(format!(
                    "{} keypoint sets for {} people",
                    kshape[0], shape[0]
                )));
            }
            group(&kp)
        } else {
            Vec::new()
        };
        Ok(Labels { joints, keypoints })
    }
}

/// Writes one sample file (the heatmaps and labels) of a dataset.
/// `k` is the number of joints per person (the label arrays are `[n, k, 3]`, also for n = 0).
pub fn write_sample(
    path: &Path,
    hor: (&[f32], [usize; 3]),
    ver: (&[f32], [usize; 3]),
    labels: &Labels,
    k: usize,
) -> Result<()> {
    let io = |e: std::io::Error| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let mut npz = npyz::npz::NpzWriter::create(path).map_err(io)?;
    let mut put = |name: &str, shape: &[usize], data: &[f32]| -> std::io::Result<()> {
        let opts = zip::write::FileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated)
            .last_modified_time(zip::DateTime::default()); // byte-reproducible files
        let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        let mut w = npz
            .array::<f32>(name, opts)?
            .default_dtype()
            .shape(&shape)
            .begin_nd()?;
        w.extend(data.iter().copied())?;
        w.finish()
    };
    put("hor", &hor.1, hor.0).map_err(io)?;
    put("ver", &ver.1, ver.0).map_err(io)?;
    let flat = |people: &[Vec<[f64; 3]>]| -> Vec<f32> {
        people
            .iter()
            .flatten()
            .flatten()
            .map(|&v| v as f32)
            .collect()
    };
    put(
        "joints",
        &[labels.joints.len(), k, 3],
        &flat(&labels.joints),
    )
    .map_err(io)?;
    if !labels.keypoints.is_empty() {
        put(
            "keypoints",
            &[labels.keypoints.len(), k, 3],
            &flat(&labels.keypoints),
        )
        .map_err(io)?;
    }
    Ok(())
}
