//! Pose and joint decoders (contract section 7) on the pseudo-3D deformable attention
//! (sections 5 and 6).

use candle_core::{Device, Tensor};
use candle_nn::ops::{sigmoid, softmax_last_dim};
use raptr_kernels::{apply_view_mask, DeformSampling, KernelPath, ViewLayout};

use crate::config::Config;
use crate::error::Result;
use crate::nn::{LayerNorm, Linear, Mlp, MultiheadAttention};
use crate::position::ViewGeometry;
use crate::weights::Scope;

/// The two views as the pseudo-3D attention sees them: horizontal maps span (u_x, u_z), vertical
/// maps (u_y, u_z); offsets are divided per level by `(W_s, H_s, D_s)`.
#[derive(Clone, Debug)]
pub(crate) struct DecoderGeometry {
    sampler: DeformSampling,
    normalizer: Tensor,
}

impl DecoderGeometry {
    pub(crate) fn new(hor: &ViewGeometry, ver: &ViewGeometry, kernels: KernelPath) -> Result<Self> {
        let views = vec![
            ViewLayout {
                levels: hor.levels.clone(),
                col_axis: 0,
                row_axis: 2,
            },
            ViewLayout {
                levels: ver.levels.clone(),
                col_axis: 1,
                row_axis: 2,
            },
        ];
        let norm: Vec<f32> = hor
            .levels
            .iter()
            .zip(&ver.levels)
            .flat_map(|(&(d, w), &(_, h))| [w as f32, h as f32, d as f32])
            .collect();
        let levels = hor.levels.len();
        Ok(Self {
            sampler: DeformSampling::new(views, 3, kernels)?,
            normalizer: Tensor::from_vec(norm, (1, 1, 1, levels, 1, 3), &Device::Cpu)?,
        })
    }
}

/// `σ⁻¹(x) = log(max(x, 1e-5) / max(1 - x, 1e-5))` after clamping x to [0, 1].
fn inverse_sigmoid(x: &Tensor) -> Result<Tensor> {
    let x = x.clamp(0f32, 1f32)?;
    let num = x.clamp(1e-5f32, f32::MAX)?;
    let den = (1.0 - &x)?.clamp(1e-5f32, f32::MAX)?;
    Ok((num / den)?.log()?)
}

/// Iterative refinement: `σ(σ⁻¹(reference) + delta)`.
fn refine(reference: &Tensor, delta: &Tensor) -> Result<Tensor> {
    Ok(sigmoid(&(inverse_sigmoid(reference)? + delta)?)?)
}

/// Pseudo-3D deformable attention with the optional view-selection mask.
#[derive(Clone, Debug)]
struct Pseudo3dAttn {
    /// `sampling_offsets` and `attention_weights` as one product on the query.
    query_proj: Linear,
    value_proj: Linear,
    output_proj: Linear,
    view_mask: Option<Mlp>,
    heads: usize,
    levels: usize,
    points: usize,
}

const VIEWS: usize = 2;

impl Pseudo3dAttn {
    fn load(vb: &Scope, cfg: &Config, points: usize) -> Result<Self> {
        let (d, m, s) = (cfg.d_model, cfg.num_heads, cfg.num_levels);
        let query_proj = Linear::stacked(
            vb,
            &[
                ("sampling_offsets", m * s * points * 3),
                ("attention_weights", m * s * points * VIEWS),
            ],
            d,
        )?;
        Ok(Self {
            query_proj,
            value_proj: Linear::load(&vb.pp("value_proj"), d, d)?,
            output_proj: Linear::load(&vb.pp("output_proj"), d, d)?,
            view_mask: cfg
                .view_selection
                .then(|| Mlp::load(&vb.pp("view_mask"), &[d, d, points * VIEWS]))
                .transpose()?,
            heads: m,
            levels: s,
            points,
        })
    }

    /// `memory` `[B, n_hor + n_ver, d]` -> values `[B, n, M, Dh]`.
    fn project_values(&self, memory: &Tensor) -> Result<Tensor> {
        let (b, n, d) = memory.dims3()?;
        Ok(self
            .value_proj
            .forward(memory)?
            .reshape((b, n, self.heads, d / self.heads))?)
    }

    /// `query` `[Bq, Q, d]`, `reference` `[Bq, Q, J, 3]` (point p uses reference `p / (P/J)`),
    /// `values` from [`Self::project_values`]. Returns the output and the view-mask logits.
    fn forward(
        &self,
        query: &Tensor,
        reference: &Tensor,
        values: &Tensor,
        geom: &DecoderGeometry,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let (bq, q, _) = query.dims3()?;
        let (m, s, p) = (self.heads, self.levels, self.points);
        let j = reference.dim(2)?;
        let per_ref = p / j;
        let reference = reference
            .unsqueeze(3)?
            .broadcast_as((bq, q, j, per_ref, 3))?
            .contiguous()?
            .reshape((bq, q, 1, 1, p, 3))?;
        let projected = self.query_proj.forward(query)?;
        let offsets = projected
            .narrow(2, 0, m * s * p * 3)?
            .reshape((bq, q, m, s, p, 3))?;
        let loc = offsets
            .broadcast_div(&geom.normalizer)?
            .broadcast_add(&reference)?;
        let logits = projected
            .narrow(2, m * s * p * 3, m * s * p * VIEWS)?
            .reshape((bq, q, m, s * p * VIEWS))?;
        let mut weights = softmax_last_dim(&logits)?.reshape((bq, q, m, s, p, VIEWS))?;
        let mask_logits = match &self.view_mask {
            Some(mlp) => {
                let lg = mlp.forward(query)?.reshape((bq, q, p, VIEWS))?;
                weights = apply_view_mask(&weights, &lg)?;
                Some(lg)
            }
            None => None,
        };
        let out = geom.sampler.forward(values, &loc, &weights)?;
        Ok((self.output_proj.forward(&out)?, mask_logits))
    }
}

/// Self-attention, pseudo-3D cross-attention and FFN, each with a residual and LayerNorm.
#[derive(Clone, Debug)]
struct DecoderLayer {
    self_attn: MultiheadAttention,
    norm1: LayerNorm,
    cross_attn: Pseudo3dAttn,
    norm2: LayerNorm,
    linear1: Linear,
    linear2: Linear,
    norm3: LayerNorm,
}

impl DecoderLayer {
    fn load(vb: &Scope, cfg: &Config, points: usize) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            self_attn: MultiheadAttention::load(&vb.pp("self_attn"), d, cfg.num_heads)?,
            norm1: LayerNorm::load(&vb.pp("norm1"), d),
            cross_attn: Pseudo3dAttn::load(&vb.pp("cross_attn"), cfg, points)?,
            norm2: LayerNorm::load(&vb.pp("norm2"), d),
            linear1: Linear::load(&vb.pp("linear1"), d, cfg.ffn_dim)?,
            linear2: Linear::load(&vb.pp("linear2"), cfg.ffn_dim, d)?,
            norm3: LayerNorm::load(&vb.pp("norm3"), d),
        })
    }

    fn forward(
        &self,
        tgt: &Tensor,
        pos: &Tensor,
        reference: &Tensor,
        memory: &Tensor,
        geom: &DecoderGeometry,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let q = (tgt + pos)?;
        let tgt = self
            .norm1
            .forward(&(tgt + self.self_attn.forward(&q, tgt)?)?)?;
        let values = self.cross_attn.project_values(memory)?;
        let (attended, mask_logits) =
            self.cross_attn
                .forward(&(&tgt + pos)?, reference, &values, geom)?;
        let tgt = self.norm2.forward(&(tgt + attended)?)?;
        let hidden = self.linear1.forward_fused(&tgt, None, true)?;
        let out = self.linear2.forward_fused(&hidden, Some(&tgt), false)?;
        Ok((self.norm3.forward(&out)?, mask_logits))
    }
}

/// Splits an `nn.Embedding` `[n, 2d]` into `(pos, tgt)`, each `[n, d]`.
fn split_queries(vb: &Scope, n: usize, d: usize) -> Result<(Tensor, Tensor)> {
    let embed = vb.pp("query_embed").get(&[n, 2 * d], "weight");
    Ok((
        embed.narrow(1, 0, d)?.contiguous()?,
        embed.narrow(1, d, d)?.contiguous()?,
    ))
}

/// What a decoder layer leaves behind, for the stage recorder.
pub(crate) struct LayerOutput<'a> {
    /// Layer index.
    pub layer: usize,
    /// The refined references after the layer.
    pub reference: &'a Tensor,
    /// Classification logits (pose decoder only).
    pub score: Option<&'a Tensor>,
    /// The view-mask logits of the layer's cross-attention.
    pub mask_logits: Option<&'a Tensor>,
}

/// The pose decoder: N pose queries, one sampling point per joint.
#[derive(Clone, Debug)]
pub(crate) struct PoseDecoder {
    query_pos: Tensor,
    query_tgt: Tensor,
    ref_pose_head: Linear,
    pose_head: Mlp,
    class_head: Linear,
    layers: Vec<DecoderLayer>,
    joints: usize,
}

/// Result of the pose decoder.
pub(crate) struct Poses {
    /// Initial references `σ(ref_pose_head(pos))`, `[B, N, K, 3]`.
    pub reference0: Tensor,
    /// Final joints, `[B, N, K, 3]` normalised.
    pub joints: Tensor,
    /// Final classification logits, `[B, N]`.
    pub score_logits: Tensor,
}

impl PoseDecoder {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let (d, k) = (cfg.d_model, cfg.num_joints);
        let (query_pos, query_tgt) = split_queries(vb, cfg.num_queries, d)?;
        let layers = (0..cfg.pose_layers)
            .map(|i| DecoderLayer::load(&vb.pp("layers").pp(i), cfg, k))
            .collect::<Result<_>>()?;
        Ok(Self {
            query_pos,
            query_tgt,
            ref_pose_head: Linear::load(&vb.pp("ref_pose_head"), d, 3 * k)?,
            pose_head: Mlp::load(&vb.pp("pose_head"), &[d, d, d, 3 * k])?,
            class_head: Linear::load(&vb.pp("class_head"), d, 1)?,
            layers,
            joints: k,
        })
    }

    pub(crate) fn forward(
        &self,
        memory: &Tensor,
        geom: &DecoderGeometry,
        mut record: impl FnMut(LayerOutput),
    ) -> Result<Poses> {
        let b = memory.dim(0)?;
        let (n, d) = self.query_pos.dims2()?;
        let k = self.joints;
        let pos = self
            .query_pos
            .unsqueeze(0)?
            .broadcast_as((b, n, d))?
            .contiguous()?;
        let mut tgt = self
            .query_tgt
            .unsqueeze(0)?
            .broadcast_as((b, n, d))?
            .contiguous()?;
        let reference0 = sigmoid(&self.ref_pose_head.forward(&pos)?)?.reshape((b, n, k, 3))?;
        let mut reference = reference0.clone();
        let mut score_logits = Tensor::zeros((b, n), candle_core::DType::F32, &Device::Cpu)?;
        for (i, layer) in self.layers.iter().enumerate() {
            let (t, mask_logits) = layer.forward(&tgt, &pos, &reference, memory, geom)?;
            tgt = t;
            reference = refine(
                &reference,
                &self.pose_head.forward(&tgt)?.reshape((b, n, k, 3))?,
            )?;
            score_logits = self.class_head.forward(&tgt)?.squeeze(2)?;
            record(LayerOutput {
                layer: i,
                reference: &reference,
                score: Some(&score_logits),
                mask_logits: mask_logits.as_ref(),
            });
        }
        Ok(Poses {
            reference0,
            joints: reference,
            score_logits,
        })
    }
}

/// The joint decoder: refines every pose with K joint queries, one reference joint each.
#[derive(Clone, Debug)]
pub(crate) struct JointDecoder {
    query_pos: Tensor,
    query_tgt: Tensor,
    joint_head: Mlp,
    layers: Vec<DecoderLayer>,
}

impl JointDecoder {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let d = cfg.d_model;
        let (query_pos, query_tgt) = split_queries(vb, cfg.num_joints, d)?;
        let layers = (0..cfg.joint_layers)
            .map(|i| DecoderLayer::load(&vb.pp("layers").pp(i), cfg, cfg.joint_points))
            .collect::<Result<_>>()?;
        Ok(Self {
            query_pos,
            query_tgt,
            joint_head: Mlp::load(&vb.pp("joint_head"), &[d, d, d, 3])?,
            layers,
        })
    }

    /// `poses` `[B, N, K, 3]` -> refined joints `[B, N, K, 3]`.
    pub(crate) fn forward(
        &self,
        poses: &Tensor,
        memory: &Tensor,
        geom: &DecoderGeometry,
        mut record: impl FnMut(LayerOutput),
    ) -> Result<Tensor> {
        let (b, n, k, _) = poses.dims4()?;
        let d = self.query_pos.dim(1)?;
        let pos = self
            .query_pos
            .unsqueeze(0)?
            .broadcast_as((b * n, k, d))?
            .contiguous()?;
        let mut tgt = self
            .query_tgt
            .unsqueeze(0)?
            .broadcast_as((b * n, k, d))?
            .contiguous()?;
        let mut reference = poses.reshape((b * n, k, 1, 3))?;
        for (i, layer) in self.layers.iter().enumerate() {
            let (t, mask_logits) = layer.forward(&tgt, &pos, &reference, memory, geom)?;
            tgt = t;
            reference = refine(&reference, &self.joint_head.forward(&tgt)?.unsqueeze(2)?)?;
            let joints = reference.reshape((b, n, k, 3))?;
            record(LayerOutput {
                layer: i,
                reference: &joints,
                score: None,
                mask_logits: mask_logits.as_ref(),
            });
        }
        Ok(reference.reshape((b, n, k, 3))?)
    }
}
