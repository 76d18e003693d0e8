//! Evaluation metrics (the paper's Table 1), kept as sums and counts so that the metrics of
//! shards merge into exactly those of the whole. Predictions meet labels through the optimal
//! assignment of [`crate::assignment`].

use serde::{Deserialize, Serialize};

use crate::assignment::{assign, distance, mean_joint_distance};
use crate::coords::Calibration;
use crate::data::enclosing_box;
use crate::dataset::Labels;

/// COCO's per-keypoint OKS constants (sigmas) for COCO-17.
pub const COCO17_SIGMAS: [f64; 17] = [
    0.026, 0.025, 0.025, 0.035, 0.035, 0.079, 0.079, 0.072, 0.072, 0.062, 0.062, 0.107, 0.107,
    0.087, 0.087, 0.089, 0.089,
];

/// Object keypoint similarity of predicted pixels against labelled ones (COCO's definition):
/// `mean over visible k of exp(-d_k² / (2 s² κ_k²))` with `s²` the object's area and
/// `κ_k = 2 σ_k`. `visible[k]` selects the labelled keypoints; `None` when none is visible.
pub fn oks(
    pred: &[[f64; 2]],
    label: &[[f64; 2]],
    visible: &[bool],
    sigmas: &[f64],
    area: f64,
) -> Option<f64> {
    let mut total = 0.0;
    let mut count = 0;
    for k in 0..label.len() {
        if !visible[k] {
            continue;
        }
        let d2 = (pred[k][0] - label[k][0]).powi(2) + (pred[k][1] - label[k][1]).powi(2);
        let kappa = 2.0 * sigmas[k];
        total += (-d2 / (2.0 * area.max(f64::EPSILON) * kappa * kappa)).exp();
        count += 1;
    }
    (count > 0).then(|| total / count as f64)
}

/// A sum and a count: merged by adding both, read as their ratio.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Mean {
    /// Sum of the values.
    pub sum: f64,
    /// Number of values.
    pub count: u64,
}

impl Mean {
    /// Adds one value.
    pub fn add(&mut self, v: f64) {
        self.sum += v;
        self.count += 1;
    }

    /// Adds another mean's values.
    pub fn merge(&mut self, other: &Mean) {
        self.sum += other.sum;
        self.count += other.count;
    }

    /// The mean, or `None` without values.
    pub fn value(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }
}

/// The 3D box of labelled person `i`: the box enclosing its labelled joints, else its box
/// label (MMVR has boxes but no 3D joints).
fn person_box(labels: &Labels, i: usize) -> ([f64; 3], [f64; 3]) {
    match labels.joints.get(i) {
        Some(joints) => enclosing_box(joints),
        None => (labels.boxes[i].centre, labels.boxes[i].size),
    }
}

/// A predicted pose as the evaluation sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// K joints in metric radar coordinates.
    pub joints: Vec<[f64; 3]>,
    /// K image pixels, when a camera is calibrated.
    pub pixels: Option<Vec<[f64; 2]>>,
}

/// The metrics of an evaluation, as sums and counts: [`Metrics::merge`] of shard reports
/// gives exactly the report of the whole. Distances are metres; the table shows centimetres.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Joint names, in label order.
    pub joint_names: Vec<String>,
    /// Frames evaluated.
    pub frames: u64,
    /// Labelled people.
    pub labelled: u64,
    /// Reported people.
    pub predicted: u64,
    /// Matched pairs (Hungarian on the mean joint distance).
    pub matched: u64,
    /// Mean per-joint position error over matched pairs.
    pub mpjpe: Mean,
    /// The same, per joint.
    pub per_joint: Vec<Mean>,
    /// Mean absolute error per axis: horizontal (x), vertical (y), depth (z).
    pub per_axis: [Mean; 3],
    /// Distance between the centres of the boxes enclosing predicted and labelled joints.
    pub box_centre: Mean,
    /// Absolute edge-length error of those boxes, per axis.
    pub box_edges: [Mean; 3],
    /// Mean image-plane error of visible keypoints, pixels.
    pub pixel_error: Mean,
    /// Mean OKS of matched pairs (COCO-17 only).
    pub oks: Mean,
    /// How far, in pixels, the labelled 3D boxes project from the labelled image boxes (the
    /// calibration's misfit; MMVR only): the distance between the image box's centre and the
    /// centre of the box around the 3D box's projected corners.
    #[serde(default)]
    pub calibration_misfit: Mean,
    /// Every matched person, for plots; not part of the report file.
    #[serde(skip)]
    pub matches: Vec<MatchedPerson>,
}

/// One matched person: how deep it stands and how far off its prediction is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchedPerson {
    /// Depth (radar z) of the labelled person's box centre, metres.
    pub depth: f64,
    /// Mean joint distance with joint labels, else the box-centre distance, metres.
    pub error: f64,
}

impl Metrics {
    /// An empty report for `joint_names`.
    pub fn new(joint_names: Vec<String>) -> Self {
        let per_joint = vec![Mean::default(); joint_names.len()];
        Self {
            joint_names,
            per_joint,
            ..Self::default()
        }
    }

    /// Adds a frame's calibration check: each labelled person with both a 3D box and an image
    /// box, the pixel distance between the image box's centre and that of the 3D box projected.
    pub fn add_calibration_check(&mut self, labels: &Labels, calib: &Calibration) {
        for (b, image) in labels.boxes.iter().zip(&labels.image_boxes) {
            let corners: Option<Vec<[f64; 2]>> = (0..8)
                .map(|k| {
                    let corner = std::array::from_fn(|a| {
                        let sign = if k >> a & 1 == 1 { 0.5 } else { -0.5 };
                        b.centre[a] + sign * b.size[a]
                    });
                    calib.to_image(corner)
                })
                .collect();
            let Some(corners) = corners else { continue };
            let span = |i: usize| {
                let (lo, hi) = corners.iter().fold((f64::MAX, f64::MIN), |(lo, hi), c| {
                    (lo.min(c[i]), hi.max(c[i]))
                });
                (lo + hi) / 2.0
            };
            let centre = [(image[0] + image[2]) / 2.0, (image[1] + image[3]) / 2.0];
            self.calibration_misfit
                .add((span(0) - centre[0]).hypot(span(1) - centre[1]));
        }
    }

    /// Adds one frame: its predictions are matched to its labelled people (Hungarian on the
    /// mean joint distance, or the box-centre distance without joints) and every sum and count
    /// grows by what the frame shows.
    pub fn add_frame(&mut self, preds: &[Prediction], labels: &Labels) {
        self.frames += 1;
        self.labelled += labels.people() as u64;
        self.predicted += preds.len() as u64;
        let cost: Vec<Vec<f64>> = (0..labels.people())
            .map(|l| {
                preds
                    .iter()
                    .map(|p| match labels.joints.get(l) {
                        Some(joints) => mean_joint_distance(&p.joints, joints),
                        None => distance(&enclosing_box(&p.joints).0, &person_box(labels, l).0),
                    })
                    .collect()
            })
            .collect();
        for (li, pi) in assign(&cost).into_iter().enumerate() {
            let Some(pi) = pi else { continue };
            let pred = &preds[pi];
            self.matched += 1;
            let (pc, pe) = enclosing_box(&pred.joints);
            let (lc, le) = person_box(labels, li);
            let error = match labels.joints.get(li) {
                Some(label) => mean_joint_distance(&pred.joints, label),
                None => distance(&pc, &lc),
            };
            self.matches.push(MatchedPerson {
                depth: lc[2],
                error,
            });
            if let Some(label) = labels.joints.get(li) {
                for (k, (p, l)) in pred.joints.iter().zip(label).enumerate() {
                    let d = distance(p, l);
                    self.mpjpe.add(d);
                    self.per_joint[k].add(d);
                    for a in 0..3 {
                        self.per_axis[a].add((p[a] - l[a]).abs());
                    }
                }
            }
            self.box_centre.add(distance(&pc, &lc));
            for a in 0..3 {
                self.box_edges[a].add((pe[a] - le[a]).abs());
            }
            if let (Some(pixels), Some(lp)) = (&pred.pixels, labels.keypoints.get(li)) {
                self.add_pixels(pixels, lp);
            }
        }
    }

    fn add_pixels(&mut self, pixels: &[[f64; 2]], label: &[[f64; 3]]) {
        let visible: Vec<bool> = label.iter().map(|k| k[2] > 0.0).collect();
        for (p, l) in pixels.iter().zip(label).filter(|(_, l)| l[2] > 0.0) {
            self.pixel_error
                .add(((p[0] - l[0]).powi(2) + (p[1] - l[1]).powi(2)).sqrt());
        }
        if label.len() == COCO17_SIGMAS.len() {
            let lab: Vec<[f64; 2]> = label.iter().map(|k| [k[0], k[1]]).collect();
            let vis: Vec<&[f64; 2]> = lab
                .iter()
                .zip(&visible)
                .filter(|(_, v)| **v)
                .map(|(k, _)| k)
                .collect();
            let span = |i: usize| {
                let (lo, hi) = vis
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), k| {
                        (lo.min(k[i]), hi.max(k[i]))
                    });
                (hi - lo).max(1.0)
            };
            if !vis.is_empty() {
                if let Some(o) = oks(pixels, &lab, &visible, &COCO17_SIGMAS, span(0) * span(1)) {
                    self.oks.add(o);
                }
            }
        }
    }

    /// Adds another report (a shard of the same evaluation). Fails when the joints differ.
    pub fn merge(&mut self, other: &Metrics) -> std::result::Result<(), String> {
        if other.joint_names != self.joint_names {
            return Err("the reports have different joints".into());
        }
        self.frames += other.frames;
        self.labelled += other.labelled;
        self.predicted += other.predicted;
        self.matched += other.matched;
        self.mpjpe.merge(&other.mpjpe);
        self.box_centre.merge(&other.box_centre);
        self.pixel_error.merge(&other.pixel_error);
        self.oks.merge(&other.oks);
        self.calibration_misfit.merge(&other.calibration_misfit);
        for (a, b) in self.per_joint.iter_mut().zip(&other.per_joint) {
            a.merge(b);
        }
        for a in 0..3 {
            self.per_axis[a].merge(&other.per_axis[a]);
            self.box_edges[a].merge(&other.box_edges[a]);
        }
        self.matches.extend_from_slice(&other.matches);
        Ok(())
    }

    /// A markdown table shaped like the paper's Table 1 (cm), then the per-joint errors.
    pub fn markdown(&self) -> String {
        let cm = |m: &Mean| {
            m.value()
                .map_or("-".to_string(), |v| format!("{:.1}", v * 100.0))
        };
        let plain = |m: &Mean, digits: usize| {
            m.value()
                .map_or("-".to_string(), |v| format!("{v:.digits$}"))
        };
        let mut s = String::new();
        s += "| frames | people | missed | spurious | MPJPE | h | v | d | box centre | box edge h | box edge v | box edge d | 2D px | OKS |\n";
        s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            self.frames,
            self.labelled,
            self.labelled - self.matched,
            self.predicted - self.matched,
            cm(&self.mpjpe),
            cm(&self.per_axis[0]),
            cm(&self.per_axis[1]),
            cm(&self.per_axis[2]),
            cm(&self.box_centre),
            cm(&self.box_edges[0]),
            cm(&self.box_edges[1]),
            cm(&self.box_edges[2]),
            plain(&self.pixel_error, 1),
            plain(&self.oks, 3),
        );
        if let Some(px) = self.calibration_misfit.value() {
            s += &format!(
                "\nCalibration check: the labelled radar boxes project {px:.1} px (mean over {} people) from the labelled image boxes; the 2D columns carry that misfit.\n",
                self.calibration_misfit.count
            );
        }
        if self.matched > 0 && self.mpjpe.count == 0 {
            s += "\nNo 3D joint labels (MMVR labels people with boxes and 2D keypoints): the MPJPE columns are empty.\n";
        }
        if self.matched > 0 && self.pixel_error.count == 0 {
            s += "\nNo 2D labels to score (no visible keypoints, or a calibration without a camera): the 2D px and OKS columns are empty.\n";
        }
        s += "\n| joint | MPJPE (cm) |\n|---|---|\n";
        for (name, m) in self.joint_names.iter().zip(&self.per_joint) {
            s += &format!("| {name} | {} |\n", cm(m));
        }
        s
    }
}
