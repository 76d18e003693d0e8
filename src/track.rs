//! Tracking: each pose of a window takes the id of the previous window's pose it matches
//! (the optimal assignment on the mean joint distance, within [`TRACK_GATE_M`]), or a new one.

use crate::assignment::{assign, mean_joint_distance};
use crate::estimator::Pose;

/// A pose further than this (mean joint distance, metres) from every pose of the previous
/// window starts a new track.
pub const TRACK_GATE_M: f64 = 0.5;

/// Track ids across the windows of one recording.
#[derive(Clone, Debug, Default)]
pub struct Tracker {
    /// The previous labelled window's poses: their ids and metric radar joints.
    last: Vec<(u64, Vec<[f64; 3]>)>,
    /// The last id given.
    next: u64,
}

impl Tracker {
    /// Sets each pose's [`Pose::track`]: the id of the previous window's pose it matches, or a
    /// new id.
    pub fn label(&mut self, poses: &mut [Pose]) {
        let joints = |p: &Pose| -> Vec<[f64; 3]> { p.joints.iter().map(|j| j.radar).collect() };
        let cost: Vec<Vec<f64>> = poses
            .iter()
            .map(|p| {
                let now = joints(p);
                self.last
                    .iter()
                    .map(|(_, before)| mean_joint_distance(&now, before))
                    .collect()
            })
            .collect();
        let matched = if self.last.is_empty() {
            vec![None; poses.len()]
        } else {
            assign(&cost)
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

    /// Ends the recording: the next window's people are new tracks (ids keep increasing).
    pub fn end_recording(&mut self) {
        self.last.clear();
    }
}
