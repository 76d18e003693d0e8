//! Model hyper-parameters (contract section 1): the file form and the validated form.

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
        if self.std.is_finite()
            && self.std != 0.0
            && self.mean.is_finite()
            && self.nan_fill.is_finite()
        {
            Ok(())
        } else {
            Err(Error::Config(format!(
                "`preprocess.{view}` needs finite values and a non-zero std"
            )))
        }
    }

    /// Applies the preprocessing in place.
    pub fn apply(&self, data: &mut [f32]) {
        let scale = 1.0 / self.std;
        for x in data {
            let mut v = *x;
            if self.log {
                v = v.ln();
            }
            if !v.is_finite() {
                v = self.nan_fill;
            }
            *x = (v - self.mean) * scale;
        }
    }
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
    /// Checks both views.
    pub fn check(&self) -> Result<()> {
        self.hor.check("hor")?;
        self.ver.check("ver")
    }
}

/// The config as stored in a weight file (`raptr_config`): every key optional, so that a missing
/// one is reported by name rather than by a parser.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    num_frames: Option<usize>,
    hor_shape: Option<[usize; 2]>,
    ver_shape: Option<[usize; 2]>,
    num_joints: Option<usize>,
    backbone_width: Option<usize>,
    d_model: Option<usize>,
    ffn_dim: Option<usize>,
    num_heads: Option<usize>,
    num_levels: Option<usize>,
    enc_layers: Option<usize>,
    pose_layers: Option<usize>,
    joint_layers: Option<usize>,
    num_queries: Option<usize>,
    enc_points: Option<usize>,
    joint_points: Option<usize>,
    view_selection: Option<bool>,
    joint_names: Option<Vec<String>>,
    preprocess: Option<ViewPreprocess>,
    preprocess_days: Option<BTreeMap<String, ViewPreprocess>>,
}

/// Validated hyper-parameters; see contract section 1 for each key.
#[derive(Clone, Debug, PartialEq, Serialize)]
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
    pub preprocess: ViewPreprocess,
    /// Per-recording-day preprocessing (MMVR's `dXsY` folders), replacing `preprocess` for that
    /// day's recordings; stored as `{"5": {"hor": ..., "ver": ...}}`.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub preprocess_days: BTreeMap<u32, ViewPreprocess>,
}

macro_rules! required {
    ($file:ident, $($key:ident),+) => {
        ($($file.$key.ok_or_else(|| Error::Config(format!("missing key `{}`", stringify!($key))))?),+)
    };
}

impl Config {
    /// Parses and validates the JSON of a `raptr_config`.
    pub fn from_json(json: &str) -> Result<Self> {
        let file: FileConfig =
            serde_json::from_str(json).map_err(|e| Error::Config(format!("invalid JSON: {e}")))?;
        let (num_frames, hor_shape, ver_shape, num_joints, backbone_width, d_model, ffn_dim) = required!(
            file,
            num_frames,
            hor_shape,
            ver_shape,
            num_joints,
            backbone_width,
            d_model,
            ffn_dim
        );
        let (num_heads, num_levels, enc_layers, pose_layers, joint_layers, num_queries) = required!(
            file,
            num_heads,
            num_levels,
            enc_layers,
            pose_layers,
            joint_layers,
            num_queries
        );
        let (enc_points, joint_points, view_selection, joint_names) =
            required!(file, enc_points, joint_points, view_selection, joint_names);
        let preprocess = file.preprocess.unwrap_or(ViewPreprocess {
            hor: Preprocess::identity(),
            ver: Preprocess::identity(),
        });
        let mut preprocess_days = BTreeMap::new();
        for (day, p) in file.preprocess_days.unwrap_or_default() {
            let number = day.parse().map_err(|_| {
                Error::Config(format!("`preprocess_days` key {day:?} is not a day number"))
            })?;
            preprocess_days.insert(number, p);
        }
        let cfg = Config {
            num_frames,
            hor_shape,
            ver_shape,
            num_joints,
            backbone_width,
            d_model,
            ffn_dim,
            num_heads,
            num_levels,
            enc_layers,
            pose_layers,
            joint_layers,
            num_queries,
            enc_points,
            joint_points,
            view_selection,
            joint_names,
            preprocess,
            preprocess_days,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::Config(msg));
        let positive = [
            ("num_frames", self.num_frames),
            ("num_joints", self.num_joints),
            ("backbone_width", self.backbone_width),
            ("d_model", self.d_model),
            ("ffn_dim", self.ffn_dim),
            ("num_heads", self.num_heads),
            ("num_queries", self.num_queries),
            ("enc_points", self.enc_points),
            ("joint_points", self.joint_points),
            ("hor_shape[0]", self.hor_shape[0]),
            ("hor_shape[1]", self.hor_shape[1]),
            ("ver_shape[0]", self.ver_shape[0]),
            ("ver_shape[1]", self.ver_shape[1]),
        ];
        if let Some((key, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return bad(format!("`{key}` must be positive"));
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

    /// The preprocessing of recording day `day`, or the default one.
    pub fn preprocess_for_day(&self, day: Option<u32>) -> &ViewPreprocess {
        day.and_then(|d| self.preprocess_days.get(&d))
            .unwrap_or(&self.preprocess)
    }

    /// The config as the JSON that weight files carry.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a config always serialises")
    }
}
