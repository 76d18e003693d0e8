//! The embedding API: raw heatmaps in, poses in world coordinates out.

use std::path::Path;

use candle_core::{Device, Tensor};
use ndarray::Array4;
use serde::Serialize;

use crate::config::ViewPreprocess;
use crate::coords::Calibration;
use crate::error::{Error, Result};
use crate::model::{Model, ModelOutput};

/// Per-call choices of [`Estimator::infer`].
#[derive(Clone, Debug)]
pub struct InferOptions {
    /// Report a pose when `σ(score) >= threshold`.
    pub threshold: f32,
    /// Keep at most this many poses per sample (highest scores first).
    pub max_people: Option<usize>,
    /// Also report the pose decoder's joints, before the joint decoder.
    pub initial_poses: bool,
}

impl Default for InferOptions {
    fn default() -> Self {
        Self {
            threshold: 0.5,
            max_people: None,
            initial_poses: false,
        }
    }
}

/// One joint in every coordinate system.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Joint {
    /// The config's joint name.
    pub name: String,
    /// World coordinates, metres.
    pub world: [f64; 3],
    /// Metric radar coordinates, metres.
    pub radar: [f64; 3],
    /// Normalised radar coordinates in [0, 1]³.
    pub normalized: [f64; 3],
    /// Image pixel `(u, v)` when a camera is calibrated and the joint is in front of it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pixel: Option<[f64; 2]>,
}

/// One detected person.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Pose {
    /// Index of the pose query that found the person.
    pub query: usize,
    /// Confidence `σ(score)` in [0, 1].
    pub score: f32,
    /// The refined joints.
    pub joints: Vec<Joint>,
    /// The pose decoder's joints, when asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub initial_joints: Option<Vec<Joint>>,
}

/// A model with its calibration and preprocessing: load once, infer many times, from any number
/// of threads (`Estimator` is `Send + Sync` and holds no mutable state).
#[derive(Clone, Debug)]
pub struct Estimator {
    model: Model,
    calibration: Calibration,
    preprocess: ViewPreprocess,
}

impl Estimator {
    /// Pairs a model with a calibration; preprocessing comes from the model's config.
    pub fn new(model: Model, calibration: Calibration) -> Self {
        let preprocess = model.config().preprocess.clone();
        Self {
            model,
            calibration,
            preprocess,
        }
    }

    /// Loads a weight file and a calibration file.
    pub fn load(weights: &Path, calibration: &Path) -> Result<Self> {
        Ok(Self::new(
            Model::load(weights)?,
            Calibration::load(calibration)?,
        ))
    }

    /// Replaces the config's preprocessing (e.g. another recording day's statistics).
    pub fn with_preprocess(mut self, preprocess: ViewPreprocess) -> Self {
        self.preprocess = preprocess;
        self
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The calibration.
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The preprocessing in use.
    pub fn preprocess(&self) -> &ViewPreprocess {
        &self.preprocess
    }

    /// Raw heatmaps `hor` `[B, T, D, W]` and `ver` `[B, T, D, H]` -> per sample, the poses above
    /// the threshold, highest score first. NaN and infinities are replaced as the preprocessing
    /// says before the model sees them.
    pub fn infer(
        &self,
        hor: &Array4<f32>,
        ver: &Array4<f32>,
        opts: &InferOptions,
    ) -> Result<Vec<Vec<Pose>>> {
        self.infer_with(hor, ver, &self.preprocess, opts)
    }

    /// Like [`Estimator::infer`] with another preprocessing for this call (e.g. the recording
    /// day's statistics, [`crate::Config::preprocess_for_day`]).
    pub fn infer_with(
        &self,
        hor: &Array4<f32>,
        ver: &Array4<f32>,
        preprocess: &ViewPreprocess,
        opts: &InferOptions,
    ) -> Result<Vec<Vec<Pose>>> {
        let out = self.model.forward(
            &self.prepare(hor, &preprocess.hor)?,
            &self.prepare(ver, &preprocess.ver)?,
        )?;
        self.poses(&out, opts)
    }

    fn prepare(&self, x: &Array4<f32>, pre: &crate::config::Preprocess) -> Result<Tensor> {
        let mut data: Vec<f32> = x.iter().copied().collect();
        pre.apply(&mut data);
        Ok(Tensor::from_vec(data, x.shape(), &Device::Cpu)?)
    }

    /// Turns model output into reported poses (selection, sorting, coordinates).
    pub fn poses(&self, out: &ModelOutput, opts: &InferOptions) -> Result<Vec<Vec<Pose>>> {
        let joints = to_nested(&out.joints)?;
        let initial = to_nested(&out.initial_joints)?;
        let scores: Vec<Vec<f32>> = out.scores.to_vec2()?;
        let coordinates = joints.iter().chain(&initial).flatten().flatten().flatten();
        if !coordinates
            .chain(scores.iter().flatten())
            .all(|v| v.is_finite())
        {
            return Err(Error::Input(
                "the model's output is not finite (are the input values far out of range?)".into(),
            ));
        }
        let names = &self.model.config().joint_names;
        let mut result = Vec::with_capacity(scores.len());
        for (b, sample_scores) in scores.iter().enumerate() {
            let mut order: Vec<usize> = (0..sample_scores.len())
                .filter(|&n| sample_scores[n] >= opts.threshold)
                .collect();
            order.sort_by(|&a, &c| {
                sample_scores[c]
                    .total_cmp(&sample_scores[a])
                    .then(a.cmp(&c))
            });
            if let Some(max) = opts.max_people {
                order.truncate(max);
            }
            let poses = order
                .into_iter()
                .map(|n| Pose {
                    query: n,
                    score: sample_scores[n],
                    joints: self.joints(names, &joints[b][n]),
                    initial_joints: opts
                        .initial_poses
                        .then(|| self.joints(names, &initial[b][n])),
                })
                .collect();
            result.push(poses);
        }
        Ok(result)
    }

    fn joints(&self, names: &[String], normalized: &[Vec<f32>]) -> Vec<Joint> {
        names
            .iter()
            .zip(normalized)
            .map(|(name, u)| {
                let u = [u[0] as f64, u[1] as f64, u[2] as f64];
                let radar = self.calibration.to_radar(u);
                Joint {
                    name: name.clone(),
                    world: self.calibration.to_world(radar),
                    radar,
                    normalized: u,
                    pixel: self.calibration.to_image(radar),
                }
            })
            .collect()
    }
}

/// `[B, N, K, 3]` as nested vectors.
fn to_nested(t: &Tensor) -> Result<Vec<Vec<Vec<Vec<f32>>>>> {
    let (b, n, k, c) = t.dims4()?;
    let flat: Vec<f32> = t.flatten_all()?.to_vec1()?;
    if c != 3 {
        return Err(Error::Input(format!(
            "joints have {c} coordinates, expected 3"
        )));
    }
    Ok((0..b)
        .map(|i| {
            (0..n)
                .map(|j| {
                    (0..k)
                        .map(|l| flat[((i * n + j) * k + l) * 3..][..3].to_vec())
                        .collect()
                })
                .collect()
        })
        .collect())
}
