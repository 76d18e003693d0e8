//! Streaming: a gateway pushes one frame pair at a time and gets the poses of the window of T
//! frames that ends there. The stream is wiring of the library's parts: each frame is checked
//! and preprocessed once, when pushed ([`Estimator::prepare_frame`]), kept in a
//! [`Window`] (the readers' stacking rule, [`crate::window`]), inferred with
//! [`Estimator::infer_frames`], and its people keep their ids ([`Tracker`]).

use std::sync::Arc;

use ndarray::ArrayView2;

use crate::error::{Error, Result};
use crate::estimator::{Estimator, InferOptions, PreparedFrame, SampleOutcome};
use crate::model::Workspace;
use crate::report::StreamLine;
use crate::track::Tracker;
use crate::window::Window;

/// The poses of the window that ends at a pushed frame.
#[derive(Clone, Debug, PartialEq)]
pub struct WindowPoses {
    /// The frame the window ends at.
    pub frame_id: u64,
    /// Its poses, or why it has none.
    pub outcome: SampleOutcome,
}

impl WindowPoses {
    /// The window's line, as `raptr-infer stream` and the C ABI write it.
    pub fn line(&self) -> StreamLine {
        StreamLine {
            frame_id: self.frame_id,
            poses: self.outcome.as_ref().ok().cloned(),
            error: self.outcome.as_ref().err().cloned(),
            ..StreamLine::default()
        }
    }
}

/// A stream of frame pairs from one pair of radars, bound to a shared estimator. Streams are
/// independent: many may share one estimator from many threads.
pub struct PoseStream {
    estimator: Arc<Estimator>,
    options: InferOptions,
    window: Window<PreparedFrame>,
    tracks: Tracker,
    /// The stream's own scratch memory, kept from one window to the next.
    workspace: Workspace,
}

impl PoseStream {
    /// A stream on `estimator` with `options` (checked here).
    pub fn new(estimator: Arc<Estimator>, options: InferOptions) -> Result<Self> {
        options.validate()?;
        let t = estimator.model().config().num_frames;
        Ok(Self {
            estimator,
            options,
            window: Window::new(t),
            tracks: Tracker::default(),
            workspace: Workspace::default(),
        })
    }

    /// The estimator the stream runs on.
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// The config of the stream's model (its frame shapes).
    pub fn config(&self) -> &crate::Config {
        self.estimator.model().config()
    }

    /// Forgets the window: the next frame starts a new recording.
    pub fn reset(&mut self) {
        self.window.clear();
        self.tracks.end_recording();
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
        let (frame, new_recording) = self.prepare(frame_id, hor, ver)?;
        let stacked = self.window.stack_with((frame_id, &frame), new_recording);
        let mut outcome = infer(
            &self.estimator,
            &self.options,
            &stacked,
            &mut self.workspace,
        )?;
        self.add_prepared(frame_id, frame, new_recording);
        if let Ok(poses) = &mut outcome {
            self.tracks.label(poses);
        }
        Ok(WindowPoses { frame_id, outcome })
    }

    /// Adds a frame to the window without inferring it (for a caller that skips stale windows
    /// when inference falls behind); the same checks as [`PoseStream::push`].
    pub fn add(&mut self, frame_id: u64, hor: ArrayView2<f32>, ver: ArrayView2<f32>) -> Result<()> {
        let (frame, new_recording) = self.prepare(frame_id, hor, ver)?;
        self.add_prepared(frame_id, frame, new_recording);
        Ok(())
    }

    /// The poses of the window ending at the last frame added, `None` before any frame; their
    /// tracks continue from the last window inferred.
    pub fn poses(&mut self) -> Result<Option<WindowPoses>> {
        let Some(frame_id) = self.window.last_id() else {
            return Ok(None);
        };
        let stacked = self.window.stack();
        let mut outcome = infer(
            &self.estimator,
            &self.options,
            &stacked,
            &mut self.workspace,
        )?;
        if let Ok(poses) = &mut outcome {
            self.tracks.label(poses);
        }
        Ok(Some(WindowPoses { frame_id, outcome }))
    }

    /// Checks frame `frame_id` and preprocesses it; also whether it starts a new recording.
    fn prepare(
        &self,
        frame_id: u64,
        hor: ArrayView2<f32>,
        ver: ArrayView2<f32>,
    ) -> Result<(PreparedFrame, bool)> {
        let new_recording = self.window.starts_recording(frame_id)?;
        let frame = self
            .estimator
            .prepare_frame(hor, ver)
            .map_err(|e| match e {
                Error::Input(m) => Error::Input(format!("frame {frame_id}: {m}")),
                other => other,
            })?;
        Ok((frame, new_recording))
    }

    /// Adds a checked frame; a new recording's people are new tracks.
    fn add_prepared(&mut self, frame_id: u64, frame: PreparedFrame, new_recording: bool) {
        if new_recording {
            self.tracks.end_recording();
        }
        self.window.push(frame_id, frame, new_recording);
    }
}

/// Runs the model on a stacked window; a bad frame is named by its id, so every window that
/// holds it fails alike.
fn infer(
    estimator: &Estimator,
    options: &InferOptions,
    stacked: &[(u64, &PreparedFrame)],
    workspace: &mut Workspace,
) -> Result<SampleOutcome> {
    let frames: Vec<&PreparedFrame> = stacked.iter().map(|(_, f)| *f).collect();
    let name = |k: usize| format!("frame id {}", stacked[k].0);
    estimator.infer_frames(&frames, &name, options, workspace)
}
