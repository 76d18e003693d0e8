//! Model hyper-parameters (contract section 1): the `raptr_config` JSON of a weight file,
//! parsed into [`Config`] and checked against raptr's bounds.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Preprocessing of one view (contract section 2): optional `log`, then replacing NaN and
/// infinities by `nan_fill`, then `(x - mean) / std`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preprocess {
    /// Take the natural logarithm first.
    pub log: bool,
    /// Value that replaces NaN and +-inf (after the log).
    pub nan_fill: f32,
    /// Subtracted after the fill.
    pub mean: f32,
    /// Divides after the mean.
    pub std: f32,
}

impl Preprocess {
    /// No change: no log, fill 0, mean 0, std 1.
    pub fn identity() -> Self {
        Self {
            log: false,
            nan_fill: 0.0,
            mean: 0.0,
            std: 1.0,
        }
    }

    /// Checks that the values are usable; `view` names the view in the error.
    pub fn check(&self, view: &str) -> Result<()> {
        if !(self.std.is_finite() && self.mean.is_finite() && self.nan_fill.is_finite()) {
            return Err(Error::Config(format!(
                "`preprocess.{view}` needs finite values (mean {}, std {}, nan_fill {})",
                self.mean, self.std, self.nan_fill
            )));
        }
        if self.std <= 0.0 {
            return Err(Error::Config(format!(
                "`preprocess.{view}` has std {}: a standard deviation is positive",
                self.std
            )));
        }
        Ok(())
    }

    /// Applies the preprocessing in place to one frame; returns what it saw of the frame's
    /// values after the log: how many were not finite (and so were replaced by the fill) and
    /// whether the finite ones are all equal.
    pub fn apply(&self, data: &mut [f32]) -> FrameStats {
        let scale = 1.0 / self.std;
        let mut non_finite = 0;
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for x in data.iter_mut() {
            let mut v = *x;
            if self.log {
                v = v.ln();
            }
            if v.is_finite() {
                lo = lo.min(v);
                hi = hi.max(v);
            } else {
                v = self.nan_fill;
                non_finite += 1;
            }
            *x = (v - self.mean) * scale;
        }
        FrameStats {
            non_finite: non_finite as f64 / data.len().max(1) as f64,
            // With no finite value at all, the fraction alone judges the frame.
            constant: lo == hi,
        }
    }
}

/// What preprocessing saw of one frame of one view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameStats {
    /// The fraction of its values that were not finite after the log, 0 for no values.
    pub non_finite: f64,
    /// Whether it has finite values (after the log) and they are all equal: as a dropped frame
    /// arrives from many capture tools (all zeros without a log; under a log all zeros are not
    /// finite, and `non_finite` judges them, as it judges an all-NaN frame).
    pub constant: bool,
}

/// The preprocessing of both views.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewPreprocess {
    /// Horizontal view.
    pub hor: Preprocess,
    /// Vertical view.
    pub ver: Preprocess,
}

impl ViewPreprocess {
    /// No change to either view (what a config without `preprocess` gets).
    pub fn identity() -> Self {
        Self {
            hor: Preprocess::identity(),
            ver: Preprocess::identity(),
        }
    }

    /// Checks both views.
    pub fn check(&self) -> Result<()> {
        self.hor.check("hor")?;
        self.ver.check("ver")
    }
}

/// Most frames per sample a config may stack.
pub const MAX_FRAMES: usize = 64;
/// Most depth rows or lateral columns of a view.
pub const MAX_MAP_SIDE: usize = 4096;
/// Most joints per pose.
pub const MAX_JOINTS: usize = 256;
/// Widest backbone (torchvision's ResNet-18: 64).
pub const MAX_BACKBONE_WIDTH: usize = 512;
/// Widest transformer (the presets: 128).
pub const MAX_D_MODEL: usize = 4096;
/// Widest feed-forward hidden layer (the presets: 1024).
pub const MAX_FFN_DIM: usize = 16384;
/// Most attention heads.
pub const MAX_HEADS: usize = 64;
/// Most layers in each of the encoder, pose decoder and joint decoder.
pub const MAX_LAYERS: usize = 32;
/// Most pose queries.
pub const MAX_QUERIES: usize = 1024;
/// Most sampling points per head and level.
pub const MAX_POINTS: usize = 64;
/// Most parameters a config may describe (1 GiB of f32; the hiber preset has about 16M).
pub const MAX_PARAMETERS: u64 = 1 << 28;

/// Validated hyper-parameters; see contract section 1 for each key. The fields are the keys of
/// a weight file's `raptr_config` JSON, every one required except the two preprocessing keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Frames stacked as input channels, T.
    pub num_frames: usize,
    /// Horizontal heatmap `[D, W]`: depth rows, lateral-x columns.
    pub hor_shape: [usize; 2],
    /// Vertical heatmap `[D, H]`: depth rows, lateral-y columns.
    pub ver_shape: [usize; 2],
    /// Joints per pose, K.
    pub num_joints: usize,
    /// ResNet-18 base channels w (stages w, 2w, 4w, 8w).
    pub backbone_width: usize,
    /// Transformer width d.
    pub d_model: usize,
    /// Feed-forward hidden width.
    pub ffn_dim: usize,
    /// Attention heads M.
    pub num_heads: usize,
    /// Feature levels S (always 3: C3, C4, C5).
    pub num_levels: usize,
    /// Encoder layers.
    pub enc_layers: usize,
    /// Pose decoder layers.
    pub pose_layers: usize,
    /// Joint decoder layers.
    pub joint_layers: usize,
    /// Pose queries N.
    pub num_queries: usize,
    /// Sampling points per head and level in the encoder.
    pub enc_points: usize,
    /// Sampling points per head and level in the joint decoder.
    pub joint_points: usize,
    /// Whether the decoders' cross-attention has the view-selection mask.
    pub view_selection: bool,
    /// One name per joint.
    pub joint_names: Vec<String>,
    /// Per-view preprocessing (identity when the file has none).
    #[serde(default = "ViewPreprocess::identity")]
    pub preprocess: ViewPreprocess,
    /// Per-recording-day preprocessing (MMVR's `dXsY` folders), replacing `preprocess` for that
    /// day's recordings; stored as `{"5": {"hor": ..., "ver": ...}}`.
    #[serde(
        default,
        deserialize_with = "day_numbers",
        skip_serializing_if = "BTreeMap::is_empty"
    )]
    pub preprocess_days: BTreeMap<u32, ViewPreprocess>,
}

/// Reads `preprocess_days`, whose keys are day numbers written as JSON strings.
fn day_numbers<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> std::result::Result<BTreeMap<u32, ViewPreprocess>, D::Error> {
    let days = BTreeMap::<String, ViewPreprocess>::deserialize(deserializer)?;
    days.into_iter()
        .map(|(day, p)| match day.parse() {
            Ok(number) => Ok((number, p)),
            Err(_) => Err(serde::de::Error::custom(format!(
                "`preprocess_days` key {day:?} is not a day number"
            ))),
        })
        .collect()
}

impl Config {
    /// Parses and validates the JSON of a `raptr_config`; a missing or unknown key is an error
    /// naming it.
    pub fn from_json(json: &str) -> Result<Self> {
        let cfg: Config = serde_json::from_str(json).map_err(|e| match e.classify() {
            serde_json::error::Category::Data => Error::Config(e.to_string()),
            _ => Error::Config(format!("invalid JSON: {e}")),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the config's values and their consistency, as [`Config::from_json`] does: for
    /// a config deserialised some other way (inside a report's header).
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::Config(msg));
        // Each size key's range, checked before anything is allocated from the config: a
        // hostile or mistyped config is refused here rather than allocating what it describes.
        let ranges = [
            ("num_frames", self.num_frames, 1, MAX_FRAMES),
            ("hor_shape[0]", self.hor_shape[0], 1, MAX_MAP_SIDE),
            ("hor_shape[1]", self.hor_shape[1], 1, MAX_MAP_SIDE),
            ("ver_shape[0]", self.ver_shape[0], 1, MAX_MAP_SIDE),
            ("ver_shape[1]", self.ver_shape[1], 1, MAX_MAP_SIDE),
            ("num_joints", self.num_joints, 1, MAX_JOINTS),
            ("backbone_width", self.backbone_width, 1, MAX_BACKBONE_WIDTH),
            ("d_model", self.d_model, 1, MAX_D_MODEL),
            ("ffn_dim", self.ffn_dim, 1, MAX_FFN_DIM),
            ("num_heads", self.num_heads, 1, MAX_HEADS),
            ("enc_layers", self.enc_layers, 0, MAX_LAYERS),
            ("pose_layers", self.pose_layers, 0, MAX_LAYERS),
            ("joint_layers", self.joint_layers, 0, MAX_LAYERS),
            ("num_queries", self.num_queries, 1, MAX_QUERIES),
            ("enc_points", self.enc_points, 1, MAX_POINTS),
            ("joint_points", self.joint_points, 1, MAX_POINTS),
        ];
        for (key, value, min, max) in ranges {
            if value < min {
                return bad(format!("`{key}` must be positive"));
            }
            if value > max {
                return bad(format!(
                    "`{key}` is {value}, more than the {max} raptr accepts"
                ));
            }
        }
        let params = self.parameter_bound();
        if params > MAX_PARAMETERS {
            return bad(format!(
                "the config describes about {params} parameters, more than the {MAX_PARAMETERS} \
                 raptr accepts (backbone_width {}, d_model {}, ffn_dim {}, layers {}/{}/{})",
                self.backbone_width,
                self.d_model,
                self.ffn_dim,
                self.enc_layers,
                self.pose_layers,
                self.joint_layers
            ));
        }
        if self.num_levels != 3 {
            return bad(format!(
                "`num_levels` is {}; the backbone gives 3 (C3, C4, C5)",
                self.num_levels
            ));
        }
        if self.hor_shape[0] != self.ver_shape[0] {
            return bad(format!(
                "`hor_shape` {:?} and `ver_shape` {:?} differ in depth rows",
                self.hor_shape, self.ver_shape
            ));
        }
        if !self.d_model.is_multiple_of(self.num_heads) {
            return bad(format!(
                "`d_model` {} is not a multiple of `num_heads` {}",
                self.d_model, self.num_heads
            ));
        }
        if !self.d_model.is_multiple_of(32) {
            return bad(format!(
                "`d_model` {} is not a multiple of 32 (GroupNorm's 32 groups; sine positions need d/4)",
                self.d_model
            ));
        }
        if self.joint_names.len() != self.num_joints {
            return bad(format!(
                "`joint_names` has {} names, `num_joints` is {}",
                self.joint_names.len(),
                self.num_joints
            ));
        }
        self.preprocess.check()?;
        for (day, p) in &self.preprocess_days {
            p.check()
                .map_err(|e| Error::Config(format!("`preprocess_days.{day}`: {e}")))?;
        }
        Ok(())
    }

    /// An upper bound of the model's parameter count (every layer's weights, generously), from
    /// the bounded keys alone (so it cannot overflow).
    fn parameter_bound(&self) -> u64 {
        let (w, d, f) = (
            self.backbone_width as u64,
            self.d_model as u64,
            self.ffn_dim as u64,
        );
        let k = (self.num_joints * self.num_queries) as u64;
        // ResNet-18's convolutions: (3x3 x c^2) summed over stages c = w..8w, ~4 per stage,
        // and the stem; input projections 14 w d; each transformer layer's linears and
        // attention projections, the FFN, and per-point heads.
        let backbone = 9 * 4 * (1 + 4 + 16 + 64) * w * w + 49 * self.num_frames as u64 * w;
        let points = (self.enc_points + self.joint_points) as u64 * self.num_heads as u64 * 3 * 6;
        let layer = 8 * d * d + 2 * d * f + d * points + d * (k + 64);
        let layers = (self.enc_layers + self.pose_layers + self.joint_layers) as u64;
        backbone + 14 * w * d + layers * layer + k * d
    }

    /// Channels per attention head.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.num_heads
    }

    /// `(rows, cols)` of the three backbone levels for a map of `shape` (strides 8, 16, 32).
    pub fn level_shapes(shape: [usize; 2]) -> Vec<(usize, usize)> {
        let halve = |n: usize| n.div_ceil(2);
        let mut rows = shape[0];
        let mut cols = shape[1];
        let mut levels = Vec::new();
        for step in 0..5 {
            rows = halve(rows);
            cols = halve(cols);
            if step >= 2 {
                levels.push((rows, cols));
            }
        }
        levels
    }

    /// The preprocessing of recording day `day`: its own statistics, the default one when the
    /// config has no per-day statistics (or no day is known), and an error naming the day when
    /// the config has per-day statistics but not for this day.
    pub fn preprocess_for_day(&self, day: Option<u32>) -> Result<&ViewPreprocess> {
        match day {
            Some(d) if !self.preprocess_days.is_empty() => {
                self.preprocess_days.get(&d).ok_or_else(|| {
                    let known: Vec<String> =
                        self.preprocess_days.keys().map(u32::to_string).collect();
                    Error::Config(format!(
                        "no preprocessing statistics for recording day {d} (`preprocess_days` has \
                         days {}); export the model with them or pass --preprocess",
                        known.join(", ")
                    ))
                })
            }
            _ => Ok(&self.preprocess),
        }
    }

    /// The config as the JSON that weight files carry.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a config always serialises")
    }
}
