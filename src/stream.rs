//! Streaming: a gateway pushes one frame pair at a time and gets the poses of the window of T
//! frames that ends there. Each frame is preprocessed once, when pushed, and kept in a window
//! of the last T; the first frames of a recording are padded by the readers' rule
//! ([`crate::data::stacked_positions`]), so a stream gives exactly what a file of the same
//! frames stacked by that rule gives.

use std::collections::VecDeque;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use ndarray::ArrayView2;

use crate::config::FrameStats;
use crate::data::stacked_positions;
use crate::error::{Error, Result};
use crate::estimator::{Estimator, InferOptions, SampleOutcome};

/// One preprocessed frame pair of the window.
struct Frame {
    id: u64,
    /// The horizontal and the vertical view, preprocessed.
    views: [Vec<f32>; 2],
    /// Per view, what preprocessing saw of it.
    stats: [FrameStats; 2],
}

/// The poses of the window that ends at a pushed frame.
#[derive(Clone, Debug, PartialEq)]
pub struct WindowPoses {
    /// The frame the window ends at.
    pub frame_id: u64,
    /// Its poses, or why it has none.
    pub outcome: SampleOutcome,
}

/// A pose further than this (mean joint distance, metres) from every pose of the previous
/// window starts a new track.
pub const TRACK_GATE_M: f64 = 0.5;

/// A stream of frame pairs from one pair of radars, bound to a shared estimator. Streams are
/// independent: many may share one estimator from many threads.
pub struct PoseStream {
    estimator: Arc<Estimator>,
    options: InferOptions,
    window: VecDeque<Frame>,
    tracks: Tracks,
}

/// Track ids: each pose of a window takes the id of the previous window's pose it matches
/// (Hungarian on the mean joint distance, within [`TRACK_GATE_M`]), or a new one.
#[derive(Default)]
struct Tracks {
    /// The previous inferred window's poses: their ids and metric radar joints.
    last: Vec<(u64, Vec<[f64; 3]>)>,
    next: u64,
}

impl Tracks {
    fn label(&mut self, poses: &mut [crate::Pose]) {
        let joints =
            |p: &crate::Pose| -> Vec<[f64; 3]> { p.joints.iter().map(|j| j.radar).collect() };
        let cost: Vec<Vec<f64>> = poses
            .iter()
            .map(|p| {
                let now = joints(p);
                self.last
                    .iter()
                    .map(|(_, before)| crate::eval::mean_joint_distance(&now, before))
                    .collect()
            })
            .collect();
        let matched = if self.last.is_empty() {
            vec![None; poses.len()]
        } else {
            crate::eval::assign(&cost)
        };
        for (i, (pose, m)) in poses.iter_mut().zip(matched).enumerate() {
            let id = match m {
                Some(j) if cost[i][j] <= TRACK_GATE_M => self.last[j].0,
                _ => {
                    self.next += 1;
                    self.next
                }
            };
            pose.track = Some(id);
        }
        self.last = poses
            .iter()
            .map(|p| (p.track.unwrap_or_default(), joints(p)))
            .collect();
    }
}

impl PoseStream {
    /// A stream on `estimator` with `options` (checked here).
    pub fn new(estimator: Arc<Estimator>, options: InferOptions) -> Result<Self> {
        options.validate()?;
        Ok(Self {
            estimator,
            options,
            window: VecDeque::new(),
            tracks: Tracks::default(),
        })
    }

    /// The config of the stream's model (its frame shapes).
    pub fn config(&self) -> &crate::Config {
        self.estimator.model().config()
    }

    /// Forgets the window: the next frame starts a new recording.
    pub fn reset(&mut self) {
        self.window.clear();
        self.tracks.last.clear();
    }

    /// Adds frame `frame_id` (raw heatmaps `hor` `[D, W]`, `ver` `[D, H]`) and returns the poses
    /// of the window ending at it. Frame ids increase: a repeated or older id is an error, a gap
    /// starts a new window (as a new recording does). An error leaves the stream as it was.
    pub fn push(
        &mut self,
        frame_id: u64,
        hor: ArrayView2<f32>,
        ver: ArrayView2<f32>,
    ) -> Result<WindowPoses> {
        let mut outcome = self
            .push_inner(frame_id, hor, ver, true)?
            .expect("asked for the poses");
        if let Ok(poses) = &mut outcome {
            self.tracks.label(poses);
        }
        Ok(WindowPoses { frame_id, outcome })
    }

    /// Adds a frame to the window without inferring it (for a caller that skips stale windows
    /// when inference falls behind); the same checks as [`PoseStream::push`].
    pub fn add(&mut self, frame_id: u64, hor: ArrayView2<f32>, ver: ArrayView2<f32>) -> Result<()> {
        self.push_inner(frame_id, hor, ver, false).map(|_| ())
    }

    /// The poses of the window ending at the last frame added, `None` before any frame; their
    /// tracks continue from the last window inferred.
    pub fn poses(&mut self) -> Result<Option<WindowPoses>> {
        let Some(frame_id) = self.window.back().map(|f| f.id) else {
            return Ok(None);
        };
        let mut outcome = self.infer(&self.window.iter().collect::<Vec<_>>())?;
        if let Ok(poses) = &mut outcome {
            self.tracks.label(poses);
        }
        Ok(Some(WindowPoses { frame_id, outcome }))
    }

    /// Adds a frame and, when `infer`, returns its window's outcome. The window changes only
    /// once everything succeeded, so that an error leaves the stream as it was.
    fn push_inner(
        &mut self,
        frame_id: u64,
        hor: ArrayView2<f32>,
        ver: ArrayView2<f32>,
        infer: bool,
    ) -> Result<Option<SampleOutcome>> {
        let cfg = self.estimator.model().config();
        for (view, got, want) in [
            ("horizontal", hor.dim(), cfg.hor_shape),
            ("vertical", ver.dim(), cfg.ver_shape),
        ] {
            if [got.0, got.1] != want {
                return Err(Error::Input(format!(
                    "frame {frame_id}: the {view} view is {got:?}, the model expects {want:?}"
                )));
            }
        }
        let mut gap = false;
        if let Some(last) = self.window.back().map(|f| f.id) {
            if frame_id <= last {
                return Err(Error::Input(format!(
                    "frame {frame_id} comes after frame {last}: frame ids must increase"
                )));
            }
            gap = frame_id > last + 1;
        }
        let pre = self.estimator.preprocess();
        let prepare = |view: ArrayView2<f32>, p: &crate::config::Preprocess| {
            let mut data: Vec<f32> = view.iter().copied().collect();
            let stats = p.apply(&mut data);
            (data, stats)
        };
        let (hor, hor_stats) = prepare(hor, &pre.hor);
        let (ver, ver_stats) = prepare(ver, &pre.ver);
        let frame = Frame {
            id: frame_id,
            views: [hor, ver],
            stats: [hor_stats, ver_stats],
        };
        // The window ending at the new frame: a gap starts a new one; a full one drops its
        // oldest frame.
        let t = cfg.num_frames;
        let kept = if gap { 0 } else { self.window.len().min(t - 1) };
        let outcome = if infer {
            let earlier = self.window.iter().skip(self.window.len() - kept);
            Some(self.infer(&earlier.chain([&frame]).collect::<Vec<_>>())?)
        } else {
            None
        };
        self.window.drain(..self.window.len() - kept);
        self.window.push_back(frame);
        if gap {
            // A new recording: its people are new tracks.
            self.tracks.last.clear();
        }
        Ok(outcome)
    }

    /// Runs the model on a window (its frames in order, the newest last), stacked by the
    /// readers' rule.
    fn infer(&self, window: &[&Frame]) -> Result<SampleOutcome> {
        let cfg = self.estimator.model().config();
        let t = cfg.num_frames;
        let positions = stacked_positions(window.len() - 1, t);
        let stack = |view: usize, [d, l]: [usize; 2]| -> Result<(Tensor, Vec<FrameStats>)> {
            let mut data = Vec::with_capacity(t * d * l);
            for &p in &positions {
                data.extend_from_slice(&window[p].views[view]);
            }
            let stats = positions.iter().map(|&p| window[p].stats[view]).collect();
            Ok((Tensor::from_vec(data, (1, t, d, l), &Device::Cpu)?, stats))
        };
        let (hor, hor_stats) = stack(0, cfg.hor_shape)?;
        let (ver, ver_stats) = stack(1, cfg.ver_shape)?;
        // A bad frame is named by its id: every window that holds it fails.
        let name = |k: usize| format!("frame id {}", window[positions[k]].id);
        let mut outcomes = self.estimator.infer_prepared(
            &hor,
            &ver,
            [&hor_stats, &ver_stats],
            &name,
            &self.options,
        )?;
        Ok(outcomes.remove(0))
    }
}
