//! A pose stream fed raw radar frames: each radar's frame through its chain onto the model's
//! grids, on the model's worker pool, then the window of a [`PoseStream`].

use std::sync::Arc;
use std::time::{Duration, Instant};

use ndarray::ArrayView2;

use super::capture::{decode_adc, RawFrame};
use super::chain::HeatmapChain;
use super::description::RadarDescription;
use super::grid::Grid;
use crate::error::{Error, Result};
use crate::estimator::{Estimator, InferOptions};
use crate::stream::{PoseStream, WindowPoses};

/// The poses of the window ending at a frame pair, and where the time went.
#[derive(Clone, Debug, PartialEq)]
pub struct RadarWindow {
    /// The window's poses, as [`PoseStream::push`] gives them.
    pub poses: WindowPoses,
    /// Whether the window started afresh at this frame: the first frame, or frame ids skipped
    /// (frames lost on either radar), so the window holds no frame from before the gap.
    pub restarted: bool,
    /// Both radars' chains.
    pub chain: Duration,
    /// The model on the window.
    pub model: Duration,
}

/// Raw frames of two radars (horizontal and vertical) to poses: each frame pair's chains, then
/// the window of T frames that ends there. The chains run on the model's worker pool.
pub struct RadarPoseStream {
    radars: [RadarDescription; 2],
    chains: [HeatmapChain; 2],
    stream: PoseStream,
    last_id: Option<u64>,
}

impl RadarPoseStream {
    /// A stream on `estimator` for the radars `[horizontal, vertical]` resampled onto `grids`
    /// (whose shapes must be the model's map shapes), with `options`.
    pub fn new(
        estimator: Arc<Estimator>,
        radars: [RadarDescription; 2],
        grids: [Grid; 2],
        options: InferOptions,
    ) -> Result<Self> {
        let cfg = estimator.model().config();
        for ((grid, shape), view) in grids
            .iter()
            .zip([cfg.hor_shape, cfg.ver_shape])
            .zip(["horizontal", "vertical"])
        {
            if [grid.rows, grid.columns] != shape {
                return Err(Error::Config(format!(
                    "the {view} grid is {} x {} cells; the model reads {} x {} maps",
                    grid.rows, grid.columns, shape[0], shape[1]
                )));
            }
        }
        let [hor_grid, ver_grid] = grids;
        let chains = [
            HeatmapChain::new(&radars[0], &hor_grid)?,
            HeatmapChain::new(&radars[1], &ver_grid)?,
        ];
        Ok(Self {
            stream: PoseStream::new(estimator, options)?,
            radars,
            chains,
            last_id: None,
        })
    }

    /// Adds frame pair `frame_id` and returns the poses of the window ending at it. Frame ids
    /// increase; skipped ids start a new window ([`RadarWindow::restarted`]). An error leaves
    /// the stream as it was.
    pub fn push(&mut self, frame_id: u64, hor: &RawFrame, ver: &RawFrame) -> Result<RadarWindow> {
        let (maps, chain) = self.heatmaps(hor, ver)?;
        self.push_heatmaps(frame_id, &maps, chain)
    }

    /// [`RadarPoseStream::push`] of a frame pair whose chains already ran elsewhere: each
    /// radar's heatmap as [`RadarPoseStream::chains`] make it, and the time they took.
    pub fn push_heatmaps(
        &mut self,
        frame_id: u64,
        [hor, ver]: &[Vec<f32>; 2],
        chain: Duration,
    ) -> Result<RadarWindow> {
        let started = Instant::now();
        let restarted = self.restarts_at(frame_id);
        let poses = self.stream.push(
            frame_id,
            grid_view(hor, self.chains[0].grid())?,
            grid_view(ver, self.chains[1].grid())?,
        )?;
        self.last_id = Some(frame_id);
        Ok(RadarWindow {
            poses,
            restarted,
            chain,
            model: started.elapsed(),
        })
    }

    /// Adds frame pair `frame_id` to the window without inferring it (for a caller that skips
    /// stale windows when inference falls behind): its chains run, as the window needs its
    /// heatmaps. Returns whether the window restarted, and the chains' time.
    pub fn add(
        &mut self,
        frame_id: u64,
        hor: &RawFrame,
        ver: &RawFrame,
    ) -> Result<(bool, Duration)> {
        let (maps, chain) = self.heatmaps(hor, ver)?;
        Ok((self.add_heatmaps(frame_id, &maps)?, chain))
    }

    /// [`RadarPoseStream::add`] of a frame pair whose chains already ran elsewhere; whether
    /// the window restarted.
    pub fn add_heatmaps(&mut self, frame_id: u64, [hor, ver]: &[Vec<f32>; 2]) -> Result<bool> {
        let restarted = self.restarts_at(frame_id);
        self.stream.add(
            frame_id,
            grid_view(hor, self.chains[0].grid())?,
            grid_view(ver, self.chains[1].grid())?,
        )?;
        self.last_id = Some(frame_id);
        Ok(restarted)
    }

    /// Both radars' chains `[horizontal, vertical]`.
    pub fn chains(&self) -> &[HeatmapChain; 2] {
        &self.chains
    }

    /// Both frames' heatmaps, on the model's worker pool, and the time they took.
    fn heatmaps(&self, hor: &RawFrame, ver: &RawFrame) -> Result<([Vec<f32>; 2], Duration)> {
        let started = Instant::now();
        let [hor_chain, ver_chain] = &self.chains;
        let maps =
            self.stream.estimator().model().in_pool(|| -> Result<_> {
                Ok([hor_chain.heatmap(hor)?, ver_chain.heatmap(ver)?])
            })?;
        Ok((maps, started.elapsed()))
    }

    /// Whether frame `frame_id` starts a new window.
    fn restarts_at(&self, frame_id: u64) -> bool {
        self.last_id
            .is_none_or(|last| frame_id != last.wrapping_add(1))
    }

    /// [`RadarPoseStream::push`] of frames given as the int16 ADC values a DCA1000 sends, in
    /// the capture's order (each [`RadarDescription::frame_bytes`] / 2 values).
    pub fn push_adc(&mut self, frame_id: u64, hor: &[i16], ver: &[i16]) -> Result<RadarWindow> {
        let named = |view: &str, e: Error| match e {
            Error::Input(m) => Error::Input(format!("frame {frame_id}, {view} radar: {m}")),
            other => other,
        };
        let hor = decode_adc(hor, &self.radars[0]).map_err(|e| named("horizontal", e))?;
        let ver = decode_adc(ver, &self.radars[1]).map_err(|e| named("vertical", e))?;
        self.push(frame_id, &hor, &ver)
    }

    /// Forgets the window: the next frame starts a new recording.
    pub fn reset(&mut self) {
        self.stream.reset();
        self.last_id = None;
    }

    /// The radars `[horizontal, vertical]`.
    pub fn radars(&self) -> &[RadarDescription; 2] {
        &self.radars
    }
}

/// A chain's heatmap as the `[rows, columns]` view of its grid.
fn grid_view<'a>(map: &'a [f32], grid: &Grid) -> Result<ArrayView2<'a, f32>> {
    ArrayView2::from_shape((grid.rows, grid.columns), map)
        .map_err(|e| Error::Input(format!("heatmap: {e}")))
}
