//! The embedding API: raw heatmaps in, poses in world coordinates out.

use std::path::Path;

use candle_core::{Device, Tensor};
use ndarray::{ArrayView2, ArrayView4};
use serde::{Deserialize, Serialize};

use crate::config::{FrameStats, Preprocess, ViewPreprocess};
use crate::coords::Calibration;
use crate::error::{Error, Result, SampleError, SampleErrorKind};
use crate::model::{LoadOptions, Model, ModelOutput, Workspace};

/// Per-call choices of [`Estimator::infer`].
#[derive(Clone, Debug)]
pub struct InferOptions {
    /// Report a pose when `σ(score) >= threshold`.
    pub threshold: f32,
    /// Keep at most this many poses per sample (highest scores first).
    pub max_people: Option<usize>,
    /// Also report the pose decoder's joints, before the joint decoder.
    pub initial_poses: bool,
    /// A sample fails ([`SampleErrorKind::NonFiniteInput`]) when more than this fraction of a
    /// view's values is not finite after the log (a log of 0 or of a negative value counts):
    /// such a map would reach the model as a near-constant fill and give confident nonsense.
    pub max_non_finite: f64,
}

impl Default for InferOptions {
    fn default() -> Self {
        Self {
            threshold: 0.5,
            max_people: None,
            initial_poses: false,
            max_non_finite: 0.5,
        }
    }
}

impl InferOptions {
    /// A builder starting from the defaults, checked by [`InferOptionsBuilder::build`]:
    /// `InferOptions::builder().threshold(0.7).max_people(3).build()?`.
    pub fn builder() -> InferOptionsBuilder {
        InferOptionsBuilder(Self::default())
    }

    /// Checks that the threshold and the non-finite fraction are within [0, 1].
    pub fn validate(&self) -> Result<()> {
        if !(self.threshold.is_finite() && (0.0..=1.0).contains(&self.threshold)) {
            return Err(Error::Options(format!(
                "threshold {} must be within [0, 1]",
                self.threshold
            )));
        }
        if !(self.max_non_finite.is_finite() && (0.0..=1.0).contains(&self.max_non_finite)) {
            return Err(Error::Options(format!(
                "max_non_finite {} must be within [0, 1]",
                self.max_non_finite
            )));
        }
        Ok(())
    }
}

/// Builds [`InferOptions`] that are checked once, by [`InferOptionsBuilder::build`].
#[derive(Clone, Debug)]
pub struct InferOptionsBuilder(InferOptions);

impl InferOptionsBuilder {
    /// Report poses whose `σ(score)` is at least this, within [0, 1].
    pub fn threshold(mut self, threshold: f32) -> Self {
        self.0.threshold = threshold;
        self
    }

    /// Report at most this many poses per sample.
    pub fn max_people(mut self, max: usize) -> Self {
        self.0.max_people = Some(max);
        self
    }

    /// Also report the pose decoder's joints.
    pub fn initial_poses(mut self, yes: bool) -> Self {
        self.0.initial_poses = yes;
        self
    }

    /// Fail a sample when more than this fraction of a view is not finite, within [0, 1].
    pub fn max_non_finite(mut self, fraction: f64) -> Self {
        self.0.max_non_finite = fraction;
        self
    }

    /// The options, or [`Error::Options`] naming the value out of its range.
    pub fn build(self) -> Result<InferOptions> {
        self.0.validate()?;
        Ok(self.0)
    }
}

/// One sample's result: its poses, or why it has none.
pub type SampleOutcome = std::result::Result<Vec<Pose>, SampleError>;

/// One joint in every coordinate system.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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

/// One frame pair after the preprocessing ([`Estimator::prepare_frame`]): each view's values
/// and what the preprocessing saw of them.
#[derive(Clone, Debug)]
pub struct PreparedFrame {
    /// The horizontal and the vertical view, preprocessed, row-major.
    views: [Vec<f32>; 2],
    /// Per view, what preprocessing saw of it.
    stats: [FrameStats; 2],
}

/// One detected person.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// The person's id across the frames of a [`crate::PoseStream`] (none outside a stream).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub track: Option<u64>,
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

    /// The bundled demo model with MMVR's calibration ([`crate::bundled`]), on `options`: runs
    /// with no file beside it. Trained on synthetic scenes only: its poses of real radar data
    /// mean nothing.
    pub fn bundled(options: &LoadOptions) -> Result<Self> {
        Ok(Self::new(
            Model::from_weights_with(crate::bundled::weights()?, options)?,
            crate::bundled::calibration()?,
        ))
    }

    /// Loads a weight file and a calibration file.
    pub fn load(weights: impl AsRef<Path>, calibration: impl AsRef<Path>) -> Result<Self> {
        let weights = weights.as_ref();
        let calibration = calibration.as_ref();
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

    /// Replaces the calibration (e.g. a dataset's own).
    pub fn with_calibration(mut self, calibration: Calibration) -> Self {
        self.calibration = calibration;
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

    /// Raw heatmaps `hor` `[B, T, D, W]` and `ver` `[B, T, D, H]` (arrays or views, read where
    /// they lie: the first copy is the preprocessed model input) -> per sample, the poses above
    /// the threshold, highest score first, or the sample's [`SampleError`]. NaN and infinities
    /// are replaced as the preprocessing says before the model sees them; a view with more of
    /// them than [`InferOptions::max_non_finite`] fails its sample. The outer error is for the
    /// whole call (shapes, options, a tensor failure).
    pub fn infer<'a>(
        &self,
        hor: impl Into<ArrayView4<'a, f32>>,
        ver: impl Into<ArrayView4<'a, f32>>,
        opts: &InferOptions,
    ) -> Result<Vec<SampleOutcome>> {
        self.infer_with(hor, ver, &self.preprocess, opts)
    }

    /// Like [`Estimator::infer`] with another preprocessing for this call (e.g. the recording
    /// day's statistics, [`crate::Config::preprocess_for_day`]).
    pub fn infer_with<'a>(
        &self,
        hor: impl Into<ArrayView4<'a, f32>>,
        ver: impl Into<ArrayView4<'a, f32>>,
        preprocess: &ViewPreprocess,
        opts: &InferOptions,
    ) -> Result<Vec<SampleOutcome>> {
        self.infer_in(hor, ver, preprocess, opts, &mut Workspace::default())
    }

    /// [`Estimator::infer_with`] with the scratch memory of `workspace`, which keeps it for the
    /// caller's next call (a loop over batches, one per worker).
    pub fn infer_in<'a>(
        &self,
        hor: impl Into<ArrayView4<'a, f32>>,
        ver: impl Into<ArrayView4<'a, f32>>,
        preprocess: &ViewPreprocess,
        opts: &InferOptions,
        workspace: &mut Workspace,
    ) -> Result<Vec<SampleOutcome>> {
        opts.validate()?;
        let (hor_tensor, hor_frames) = prepare(hor.into(), &preprocess.hor)?;
        let (ver_tensor, ver_frames) = prepare(ver.into(), &preprocess.ver)?;
        self.infer_prepared(
            &hor_tensor,
            &ver_tensor,
            [&hor_frames, &ver_frames],
            &|k| format!("frame {k}"),
            opts,
            workspace,
        )
    }

    /// Checks a frame pair's shapes against the model (`hor` `[D, W]`, `ver` `[D, H]`; the one
    /// check a streamed frame gets) and preprocesses it, once, for every window that will hold
    /// it ([`Estimator::infer_frames`]).
    pub fn prepare_frame(
        &self,
        hor: ArrayView2<f32>,
        ver: ArrayView2<f32>,
    ) -> Result<PreparedFrame> {
        let cfg = self.model.config();
        for (view, got, want) in [
            ("horizontal", hor.dim(), cfg.hor_shape),
            ("vertical", ver.dim(), cfg.ver_shape),
        ] {
            if [got.0, got.1] != want {
                return Err(Error::Input(format!(
                    "the {view} view is {got:?}, the model expects {want:?}"
                )));
            }
        }
        let prepare = |view: ArrayView2<f32>, p: &Preprocess| {
            let mut data: Vec<f32> = view.iter().copied().collect();
            let stats = p.apply(&mut data);
            (data, stats)
        };
        let (hor, hor_stats) = prepare(hor, &self.preprocess.hor);
        let (ver, ver_stats) = prepare(ver, &self.preprocess.ver);
        Ok(PreparedFrame {
            views: [hor, ver],
            stats: [hor_stats, ver_stats],
        })
    }

    /// The outcome of one window: its T prepared frames, oldest first (stacked by
    /// [`crate::window`]'s rule); `frame_name(k)` names frame `k` in a [`SampleErrorKind::BadFrame`]
    /// error; `workspace` lends the pass its scratch memory (a stream keeps one).
    pub fn infer_frames(
        &self,
        frames: &[&PreparedFrame],
        frame_name: &dyn Fn(usize) -> String,
        opts: &InferOptions,
        workspace: &mut Workspace,
    ) -> Result<SampleOutcome> {
        opts.validate()?;
        let cfg = self.model.config();
        let t = cfg.num_frames;
        if frames.len() != t {
            return Err(Error::Input(format!(
                "a window of {} frames; the model stacks {t}",
                frames.len()
            )));
        }
        let stack = |view: usize, [d, l]: [usize; 2]| -> Result<Tensor> {
            let mut data = Vec::with_capacity(t * d * l);
            for f in frames {
                if f.views[view].len() != d * l {
                    return Err(Error::Input(format!(
                        "a prepared frame of {} values where the model's view has {d} x {l}: \
                         prepared by another model",
                        f.views[view].len()
                    )));
                }
                data.extend_from_slice(&f.views[view]);
            }
            Ok(Tensor::from_vec(data, (1, t, d, l), &Device::Cpu)?)
        };
        let stats =
            |view: usize| -> Vec<FrameStats> { frames.iter().map(|f| f.stats[view]).collect() };
        let (hor, ver) = (stack(0, cfg.hor_shape)?, stack(1, cfg.ver_shape)?);
        let frame_stats = [&stats(0)[..], &stats(1)[..]];
        let mut outcomes =
            self.infer_prepared(&hor, &ver, frame_stats, frame_name, opts, workspace)?;
        Ok(outcomes.remove(0))
    }

    /// Preprocessed inputs `[B, T, D, L]` -> per sample its outcome; `frames` holds, per view,
    /// what preprocessing saw of each of the `B * T` frames, `frame_name(k)` names frame `k` of
    /// a sample in errors.
    fn infer_prepared(
        &self,
        hor: &Tensor,
        ver: &Tensor,
        frames: [&[FrameStats]; 2],
        frame_name: &dyn Fn(usize) -> String,
        opts: &InferOptions,
        workspace: &mut Workspace,
    ) -> Result<Vec<SampleOutcome>> {
        let out = self.model.forward_in(hor, ver, workspace)?;
        let mut outcomes = self.poses(&out, opts)?;
        let t = self.model.config().num_frames;
        for (b, outcome) in outcomes.iter_mut().enumerate() {
            let views = [("horizontal", frames[0]), ("vertical", frames[1])];
            let failed = views.iter().find_map(|(view, stats)| {
                input_error(view, &stats[b * t..(b + 1) * t], frame_name, opts)
            });
            if let Some(e) = failed {
                *outcome = Err(e);
            }
        }
        Ok(outcomes)
    }

    /// Turns model output into reported poses (selection, sorting, coordinates); a sample
    /// whose output is not finite gets a [`SampleErrorKind::NonFiniteOutput`] error.
    pub fn poses(&self, out: &ModelOutput, opts: &InferOptions) -> Result<Vec<SampleOutcome>> {
        let joints = to_nested(&out.joints)?;
        let initial = to_nested(&out.initial_joints)?;
        let scores: Vec<Vec<f32>> = out.scores.to_vec2()?;
        let names = &self.model.config().joint_names;
        let mut result = Vec::with_capacity(scores.len());
        for (b, sample_scores) in scores.iter().enumerate() {
            let coordinates = joints[b].iter().chain(&initial[b]).flatten().flatten();
            if !coordinates.chain(sample_scores).all(|v| v.is_finite()) {
                result.push(Err(SampleError::new(
                    SampleErrorKind::NonFiniteOutput,
                    "the model's output is not finite (are the input values far out of range?)",
                )));
                continue;
            }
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
                    track: None,
                })
                .collect();
            result.push(Ok(poses));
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

/// Why one view of a sample (its T `frames`) cannot give poses, if it cannot: more of its
/// values than `max_non_finite` are not finite after the log ([`SampleErrorKind::NonFiniteInput`]),
/// or, the view being usable as a whole, one frame is ([`SampleErrorKind::BadFrame`]): more of
/// that frame's values are not finite, or it is constant, as a dropped frame arrives.
fn input_error(
    view: &str,
    frames: &[FrameStats],
    frame_name: &dyn Fn(usize) -> String,
    opts: &InferOptions,
) -> Option<SampleError> {
    let allowed = 100.0 * opts.max_non_finite;
    let whole = frames.iter().map(|f| f.non_finite).sum::<f64>() / frames.len().max(1) as f64;
    if whole > opts.max_non_finite {
        return Some(SampleError::new(
            SampleErrorKind::NonFiniteInput,
            format!(
                "the {view} view has {:.1}% values that are not finite after the log (at most \
                 {allowed}% allowed)",
                100.0 * whole
            ),
        ));
    }
    let (k, bad) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.non_finite > opts.max_non_finite || f.constant)?;
    let what = if bad.non_finite > opts.max_non_finite {
        format!(
            "has {:.1}% values that are not finite after the log (at most {allowed}% allowed)",
            100.0 * bad.non_finite
        )
    } else {
        "is constant (every value equal): a dropped frame".into()
    };
    Some(SampleError::new(
        SampleErrorKind::BadFrame,
        format!("{} of the {view} view {what}", frame_name(k)),
    ))
}

/// Preprocesses raw maps `[B, T, D, L]` (read where they lie, in any layout) into the model's
/// input; also returns what it saw of each of the `B * T` frames.
fn prepare(x: ArrayView4<f32>, pre: &Preprocess) -> Result<(Tensor, Vec<FrameStats>)> {
    let mut data: Vec<f32> = x.iter().copied().collect();
    let per_frame = (x.shape()[2] * x.shape()[3]).max(1);
    let frames = data.chunks_mut(per_frame).map(|f| pre.apply(f)).collect();
    Ok((Tensor::from_vec(data, x.shape(), &Device::Cpu)?, frames))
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
