//! Coordinates (contract sections 2 and 8): normalised radar `u` in `[0, 1]³` ↔ metric radar ↔
//! world ↔ camera ↔ image pixels (pinhole with Brown-Conrady distortion, OpenCV order).
//!
//! The calibration is JSON (the same file the PyTorch reference reads):
//!
//! ```json
//! {"axes": {"x": [-1, 4], "y": [-2, 3], "z": [8, 0]},
//!  "radar_to_world": {"R": [[1,0,0],[0,0,1],[0,-1,0]], "t": [0,0,1.2]},
//!  "radar_to_camera": {"R": [[1,0,0],[0,-1,0],[0,0,-1]], "t": [-0.5,0.3,8.5]},
//!  "camera": {"fx": 379.476, "fy": 379.476, "cx": 322.457, "cy": 241.627,
//!             "width": 640, "height": 480, "distortion": [k1, k2, p1, p2, k3]}}
//! ```
//!
//! `radar_to_camera` and `camera` are optional, together.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A rigid (or at least affine) transform `p' = R p + t`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Transform {
    /// Rotation, row-major.
    #[serde(rename = "R")]
    pub rotation: [[f64; 3]; 3],
    /// Translation.
    #[serde(rename = "t")]
    pub translation: [f64; 3],
}

impl Transform {
    fn matrix(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|r, c| self.rotation[r][c])
    }

    /// `R p + t`.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        (self.matrix() * Vector3::from(p) + Vector3::from(self.translation)).into()
    }

    /// `R⁻¹ (p - t)`; `None` when R is singular.
    pub fn invert(&self, p: [f64; 3]) -> Option<[f64; 3]> {
        let inv = self.matrix().try_inverse()?;
        Some((inv * (Vector3::from(p) - Vector3::from(self.translation))).into())
    }
}

/// Pinhole camera intrinsics with Brown-Conrady distortion `[k1, k2, p1, p2, k3]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// `[k1, k2, p1, p2, k3]`, OpenCV order.
    pub distortion: [f64; 5],
}

impl Camera {
    /// Distorts normalised image coordinates `(x, y) = (X/Z, Y/Z)`.
    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        (xd, yd)
    }

    /// Pixel `(u, v)` of a camera-frame point; `None` behind (or on) the camera plane.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        if p[2] <= 0.0 || !p.iter().all(|v| v.is_finite()) {
            return None;
        }
        let (xd, yd) = self.distort(p[0] / p[2], p[1] / p[2]);
        Some([self.fx * xd + self.cx, self.fy * yd + self.cy])
    }

    /// The undistorted normalised coordinates `(X/Z, Y/Z)` of a pixel (fixed-point iteration,
    /// as OpenCV's `undistortPoints`).
    pub fn unproject(&self, pixel: [f64; 2]) -> [f64; 2] {
        let xd = (pixel[0] - self.cx) / self.fx;
        let yd = (pixel[1] - self.cy) / self.fy;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let (dx, dy) = self.distort(x, y);
            x -= dx - xd;
            y -= dy - yd;
        }
        [x, y]
    }
}

/// The metric range `[a, b]` of one normalised axis: `metric = a + (b - a) * u`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AxisRange(pub f64, pub f64);

/// Axis ranges of the three normalised radar axes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axes {
    /// Lateral x (horizontal view's columns).
    pub x: AxisRange,
    /// Lateral y (vertical view's columns).
    pub y: AxisRange,
    /// Depth (both views' rows).
    pub z: AxisRange,
}

impl Axes {
    /// MMVR's heatmaps: depth rows from 8 m (row 0) to 0, azimuth x in [-1, 4] m, elevation y
    /// in [-2, 3] m.
    pub const MMVR: Axes = Axes {
        x: AxisRange(-1.0, 4.0),
        y: AxisRange(-2.0, 3.0),
        z: AxisRange(8.0, 0.0),
    };
    /// HIBER's heatmaps: cells of 5 cm, 160 depth rows with the radar at row 160 (depth 8 m at
    /// row 0 down to 0), 200 lateral columns centred on the radar (x and y in [-5, 5] m).
    pub const HIBER: Axes = Axes {
        x: AxisRange(-5.0, 5.0),
        y: AxisRange(-5.0, 5.0),
        z: AxisRange(8.0, 0.0),
    };

    /// A dataset's axes and its maps' `[rows, columns]` (both views alike): `mmvr` (256 x 128)
    /// or `hiber` (160 x 200).
    pub fn preset(name: &str) -> Option<(Axes, [usize; 2])> {
        match name {
            "mmvr" => Some((Self::MMVR, [256, 128])),
            "hiber" => Some((Self::HIBER, [160, 200])),
            _ => None,
        }
    }
}

/// Everything needed to turn normalised joints into world metres and image pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Metric ranges of the normalised axes.
    pub axes: Axes,
    /// Metric radar to world.
    pub radar_to_world: Transform,
    /// Metric radar to camera frame, when a camera is calibrated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radar_to_camera: Option<Transform>,
    /// Camera intrinsics, when a camera is calibrated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<Camera>,
}

/// How far `R Rᵀ` of a calibration's rotation may be from the identity (rounding of a rotation
/// written with a few decimals).
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-4;

impl Calibration {
    /// Parses and checks a calibration JSON.
    pub fn from_json(json: &str) -> Result<Self> {
        let calib: Calibration = serde_json::from_str(json)
            .map_err(|e| Error::Calibration(format!("invalid JSON: {e}")))?;
        calib.validate()?;
        Ok(calib)
    }

    /// Reads a calibration file: [`Error::Io`] when it cannot be read, [`Error::Calibration`]
    /// naming the file when it is not UTF-8 or not a valid calibration.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let in_file = |m: String| Error::Calibration(format!("{}: {m}", path.display()));
        let text = String::from_utf8(bytes).map_err(|e| in_file(format!("not UTF-8: {e}")))?;
        Self::from_json(&text).map_err(|e| match e {
            Error::Calibration(m) => in_file(m),
            other => other,
        })
    }

    /// Checks the values (axis ranges, an orthonormal rotation, a usable camera), as
    /// [`Calibration::from_json`] does: for a calibration deserialised some other way.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Calibration(m));
        for (name, AxisRange(a, b)) in [("x", self.axes.x), ("y", self.axes.y), ("z", self.axes.z)]
        {
            if !(a.is_finite() && b.is_finite()) || a == b {
                return bad(format!(
                    "axis {name} range [{a}, {b}] must be finite and non-empty"
                ));
            }
        }
        let transforms = [
            ("radar_to_world", Some(&self.radar_to_world)),
            ("radar_to_camera", self.radar_to_camera.as_ref()),
        ];
        for (name, t) in transforms {
            if let Some(t) = t {
                if !t
                    .rotation
                    .iter()
                    .flatten()
                    .chain(&t.translation)
                    .all(|v| v.is_finite())
                {
                    return bad(format!("`{name}` has a non-finite value"));
                }
                let r = t.matrix();
                if r.try_inverse().is_none() {
                    return bad(format!("`{name}.R` is singular"));
                }
                // A rotation (or, between frames of opposite handedness, a rotation with a
                // reflection): orthonormal, so that it keeps lengths.
                let off = (r * r.transpose() - nalgebra::Matrix3::identity()).amax();
                // Finite: every value was checked finite above.
                if off > ORTHONORMAL_TOLERANCE {
                    return bad(format!(
                        "`{name}.R` is not a rotation: R times its transpose is off the identity \
                         by {off:.3e} (more than {ORTHONORMAL_TOLERANCE:e}), so it would scale or \
                         shear distances"
                    ));
                }
            }
        }
        match (&self.radar_to_camera, &self.camera) {
            (Some(_), Some(c)) => {
                if !(c.fx > 0.0 && c.fy > 0.0 && c.cx.is_finite() && c.cy.is_finite())
                    || c.width == 0
                    || c.height == 0
                {
                    return bad(
                        "camera needs positive fx, fy, width, height and finite cx, cy".into(),
                    );
                }
                if !c.distortion.iter().all(|v| v.is_finite()) {
                    return bad("camera distortion has a non-finite value".into());
                }
            }
            (None, None) => {}
            _ => return bad("`radar_to_camera` and `camera` go together".into()),
        }
        Ok(())
    }

    fn ranges(&self) -> [AxisRange; 3] {
        [self.axes.x, self.axes.y, self.axes.z]
    }

    /// Normalised `u` to metric radar coordinates.
    pub fn to_radar(&self, u: [f64; 3]) -> [f64; 3] {
        let r = self.ranges();
        std::array::from_fn(|i| r[i].0 + (r[i].1 - r[i].0) * u[i])
    }

    /// Metric radar coordinates to normalised `u`.
    pub fn to_normalized(&self, radar: [f64; 3]) -> [f64; 3] {
        let r = self.ranges();
        std::array::from_fn(|i| (radar[i] - r[i].0) / (r[i].1 - r[i].0))
    }

    /// Metric radar to world.
    pub fn to_world(&self, radar: [f64; 3]) -> [f64; 3] {
        self.radar_to_world.apply(radar)
    }

    /// World to metric radar; `None` when `radar_to_world.R` is singular.
    pub fn world_to_radar(&self, world: [f64; 3]) -> Option<[f64; 3]> {
        self.radar_to_world.invert(world)
    }

    /// Image pixel of a metric radar point; `None` without a camera or behind it.
    pub fn to_image(&self, radar: [f64; 3]) -> Option<[f64; 2]> {
        let cam = self.radar_to_camera.as_ref()?.apply(radar);
        self.camera.as_ref()?.project(cam)
    }
}
