//! The decoder layer both decoders stack (contract section 7): self-attention, pseudo-3D
//! cross-attention and FFN; and the iterative refinement of references.

use candle_core::Tensor;
use candle_nn::ops::sigmoid;

use super::nn::{LayerNorm, Linear, MultiheadAttention};
use super::pseudo3d::{DecoderGeometry, Pseudo3dAttn};
use crate::config::Config;
use crate::error::Result;
use crate::weights::Scope;

/// `σ⁻¹(x) = log(max(x, 1e-5) / max(1 - x, 1e-5))` after clamping x to [0, 1].
fn inverse_sigmoid(x: &Tensor) -> Result<Tensor> {
    let x = x.clamp(0f32, 1f32)?;
    let num = x.clamp(1e-5f32, f32::MAX)?;
    let den = (1.0 - &x)?.clamp(1e-5f32, f32::MAX)?;
    Ok((num / den)?.log()?)
}

/// Iterative refinement: `σ(σ⁻¹(reference) + delta)`.
pub(super) fn refine(reference: &Tensor, delta: &Tensor) -> Result<Tensor> {
    Ok(sigmoid(&(inverse_sigmoid(reference)? + delta)?)?)
}

/// Self-attention, pseudo-3D cross-attention and FFN, each with a residual and LayerNorm.
#[derive(Clone, Debug)]
pub(super) struct DecoderLayer {
    self_attn: MultiheadAttention,
    norm1: LayerNorm,
    cross_attn: Pseudo3dAttn,
    norm2: LayerNorm,
    linear1: Linear,
    linear2: Linear,
    norm3: LayerNorm,
}

impl DecoderLayer {
    pub(super) fn load(vb: &Scope, cfg: &Config, points: usize) -> Result<Self> {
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

    pub(super) fn forward(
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
pub(super) fn split_queries(vb: &Scope, n: usize, d: usize) -> Result<(Tensor, Tensor)> {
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
