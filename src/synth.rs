//! Synthetic labelled radar scenes, for demos and tests when no real dataset is at hand.
//!
//! A scene holds 1 to `max_people` people, each a COCO-17 skeleton standing, walking or sitting
//! at a random place and heading in the radar's field of view. The radar response is a simple
//! model: every joint and the middle of every bone is a reflector, blurred by the range and
//! angle resolution into both views (horizontal: depth x lateral-x; vertical: depth x lateral-y),
//! over log-normal background noise and a few static clutter reflectors. Walking people move
//! between the T frames; the labels belong to the last frame. Everything is seeded.

use crate::coords::Calibration;

/// COCO-17 bones (pairs of joint indices), for the reflectors between joints.
const BONES: [(usize, usize); 16] = [
    (5, 7),
    (7, 9),
    (6, 8),
    (8, 10),
    (5, 6),
    (11, 12),
    (5, 11),
    (6, 12),
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),
    (0, 1),
    (0, 2),
    (1, 3),
    (2, 4),
];

/// The middle of every bone of a COCO-17 skeleton (the reflectors between its joints).
pub fn bone_middles(joints: &[[f64; 3]; 17]) -> impl Iterator<Item = [f64; 3]> + '_ {
    BONES
        .iter()
        .map(|&(a, b)| std::array::from_fn(|i| (joints[a][i] + joints[b][i]) / 2.0))
}

/// A standing COCO-17 skeleton, 1.7 m tall: (lateral, height) in metres, facing the radar.
const STANDING: [(f64, f64); 17] = [
    (0.0, 1.62),
    (0.03, 1.66),
    (-0.03, 1.66),
    (0.07, 1.64),
    (-0.07, 1.64),
    (0.19, 1.42),
    (-0.19, 1.42),
    (0.24, 1.12),
    (-0.24, 1.12),
    (0.26, 0.85),
    (-0.26, 0.85),
    (0.11, 0.92),
    (-0.11, 0.92),
    (0.12, 0.50),
    (-0.12, 0.50),
    (0.12, 0.08),
    (-0.12, 0.08),
];

/// How a synthetic person holds itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Posture {
    /// Upright, still.
    Standing,
    /// Mid-stride, moving forward.
    Walking,
    /// On a chair.
    Sitting,
}

/// Sizes of the rendered maps and the scene's ranges.
#[derive(Clone, Debug)]
pub struct SceneSpec {
    /// Frames per sample, T.
    pub frames: usize,
    /// Horizontal map `[D, W]`.
    pub hor_shape: [usize; 2],
    /// Vertical map `[D, H]`.
    pub ver_shape: [usize; 2],
    /// Most people in one scene.
    pub max_people: usize,
    /// Frames per second (walking displacement between frames).
    pub fps: f64,
}

/// One labelled synthetic sample.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Raw power `[T, D, W]`, row-major.
    pub hor: Vec<f32>,
    /// Raw power `[T, D, H]`, row-major.
    pub ver: Vec<f32>,
    /// Per person, 17 joints in metric radar coordinates at the last frame.
    pub joints: Vec<[[f64; 3]; 17]>,
    /// Per person, its posture.
    pub postures: Vec<Posture>,
}

/// The library's one seeded generator (xorshift64*), uniform and Gaussian draws: synth's scenes,
/// the radar simulator's noise and random weights ([`crate::Model::random`]) all draw from it.
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed (any value).
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-12);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// The body-frame joints (lateral, height, forward) of a posture at walking phase `phase`.
fn body(posture: Posture, phase: f64, height: f64) -> [[f64; 3]; 17] {
    let s = height / 1.7;
    std::array::from_fn(|k| {
        let (x, y) = STANDING[k];
        let (mut x, mut y, mut z) = (x * s, y * s, 0.0);
        match posture {
            Posture::Standing => {}
            Posture::Walking => {
                let swing = phase.sin();
                let side = if k % 2 == 1 { 1.0 } else { -1.0 }; // left joints have odd indices
                match k {
                    13..=16 => z = side * swing * if k >= 15 { 0.3 } else { 0.15 } * s,
                    7..=10 => z = -side * swing * if k >= 9 { 0.2 } else { 0.1 } * s,
                    _ => {}
                }
            }
            Posture::Sitting => {
                if k >= 11 {
                    // Hips on the seat, thighs forward, shins down.
                    let (sx, _) = STANDING[k];
                    x = sx * s;
                    (y, z) = match k {
                        11 | 12 => (0.50 * s, 0.0),
                        13 | 14 => (0.52 * s, 0.45 * s),
                        _ => (0.08 * s, 0.48 * s),
                    };
                } else {
                    y -= 0.42 * s;
                }
            }
        }
        [x, y, z]
    })
}

impl SceneSpec {
    /// Renders scene number `index` of the dataset seeded by `seed`.
    pub fn render(&self, seed: u64, index: u64, calib: &Calibration) -> Scene {
        let mut rng = Rng::new(seed ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03));
        let people = 1 + (rng.uniform() * self.max_people as f64) as usize % self.max_people.max(1);
        let floor = calib.axes.y.0.min(calib.axes.y.1) + 0.95;
        let mut tracks = Vec::new();
        for _ in 0..people {
            let posture = match (rng.uniform() * 3.0) as usize {
                0 => Posture::Standing,
                1 => Posture::Walking,
                _ => Posture::Sitting,
            };
            let place = [rng.range(0.0, 3.0), rng.range(2.0, 6.0)];
            let heading = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
            let height = rng.range(1.55, 1.9);
            let phase = rng.range(0.0, 2.0 * std::f64::consts::PI);
            tracks.push((posture, place, heading, height, phase));
        }
        let frames: Vec<Vec<[[f64; 3]; 17]>> = (0..self.frames)
            .map(|f| {
                let back = (self.frames - 1 - f) as f64 / self.fps;
                tracks
                    .iter()
                    .map(|&(posture, place, heading, height, phase)| {
                        let speed = if posture == Posture::Walking {
                            1.0
                        } else {
                            0.0
                        };
                        let (sin, cos) = heading.sin_cos();
                        let cx = place[0] - sin * speed * back;
                        let cz = place[1] - cos * speed * back;
                        body(posture, phase - back * 6.0, height).map(|[x, y, z]| {
                            [cx + cos * x + sin * z, floor + y, cz - sin * x + cos * z]
                        })
                    })
                    .collect()
            })
            .collect();
        let hor = self.render_view(&frames, calib, self.hor_shape, 0, &mut rng);
        let ver = self.render_view(&frames, calib, self.ver_shape, 1, &mut rng);
        Scene {
            hor,
            ver,
            joints: frames.last().cloned().unwrap_or_default(),
            postures: tracks.iter().map(|t| t.0).collect(),
        }
    }

    /// One view `[T, D, L]`: background, clutter, then every person's reflectors.
    fn render_view(
        &self,
        frames: &[Vec<[[f64; 3]; 17]>],
        calib: &Calibration,
        [rows, cols]: [usize; 2],
        lateral_axis: usize,
        rng: &mut Rng,
    ) -> Vec<f32> {
        let plane = rows * cols;
        let mut out = vec![0f32; self.frames * plane];
        let clutter: Vec<(f64, f64, f64)> = (0..4)
            .map(|_| {
                (
                    rng.range(0.0, rows as f64),
                    rng.range(0.0, cols as f64),
                    rng.range(1.5, 2.5),
                )
            })
            .collect();
        for (f, people) in frames.iter().enumerate() {
            let map = &mut out[f * plane..][..plane];
            // Log-normal background around MMVR's typical log-power (~17).
            let mut log_power: Vec<f64> = (0..plane).map(|_| 17.0 + 0.35 * rng.normal()).collect();
            let add = |row: f64, col: f64, strength: f64, log_power: &mut [f64]| {
                let (sr, sc) = (
                    1.5,
                    1.0 + 0.15 * (rows as f64 - row).max(0.0) / rows as f64 * 8.0,
                );
                let (r0, r1) = (
                    (row - 3.0 * sr).floor().max(0.0) as usize,
                    ((row + 3.0 * sr).ceil() as usize).min(rows),
                );
                let (c0, c1) = (
                    (col - 3.0 * sc).floor().max(0.0) as usize,
                    ((col + 3.0 * sc).ceil() as usize).min(cols),
                );
                for r in r0..r1 {
                    for c in c0..c1 {
                        let d = ((r as f64 - row) / sr).powi(2) + ((c as f64 - col) / sc).powi(2);
                        let p = &mut log_power[r * cols + c];
                        *p = p.max(17.0 + strength * (-0.5 * d).exp());
                    }
                }
            };
            for &(r, c, s) in &clutter {
                add(r, c, s, &mut log_power);
            }
            for joints in people {
                let mut reflect = |p: [f64; 3], strength: f64| {
                    let u = calib.to_normalized(p);
                    let (row, col) = (
                        u[2] * rows as f64 - 0.5,
                        u[lateral_axis] * cols as f64 - 0.5,
                    );
                    if row > -4.0
                        && col > -4.0
                        && row < rows as f64 + 4.0
                        && col < cols as f64 + 4.0
                    {
                        add(row, col, strength, &mut log_power);
                    }
                };
                for &j in joints {
                    reflect(j, 2.0);
                }
                for mid in bone_middles(joints) {
                    reflect(mid, 2.5);
                }
            }
            for (m, lp) in map.iter_mut().zip(log_power) {
                *m = lp.exp() as f32;
            }
        }
        out
    }
}
