//! The decoder layer both decoders stack: queries `[Bq, n, d]` through self-attention, pseudo-3D
//! cross-attention and FFN, each with a residual and LayerNorm; the iterative refinement
//! `R = σ(σ⁻¹(R) + Δ)`; and `DecoderStack`, the layers with the first self-attention (which
//! depends on the weights alone) computed once at load.
//! Implements weights/CONTRACT.md, section 7 ("Decoders"): the decoder layer.
//! Kernels: `raptr_kernels::attention` (through `nn::MultiheadAttention`),
//! `raptr_kernels::LayerNorm` (`norm1`), `raptr_kernels::FeedForward` (`norm2` to `norm3`), and
//! `raptr_kernels::DeformSampling` through `pseudo3d::Pseudo3dAttn`.

use candle_core::Tensor;
use candle_nn::ops::sigmoid;

use super::nn::{FeedForward, LayerNorm, MultiheadAttention};
use super::pseudo3d::{Pseudo3dAttn, Pseudo3dSampler};
use crate::config::Config;
use crate::error::Result;
use crate::weights::{Scope, FIRST_RESIDUAL, QUERY_POS};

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
struct DecoderLayer {
    self_attn: MultiheadAttention,
    body: LayerBody,
}

/// A decoder layer after its self-attention: `norm1`, the cross-attention and the FFN.
#[derive(Clone, Debug)]
struct LayerBody {
    norm1: LayerNorm,
    cross_attn: Pseudo3dAttn,
    /// `norm2`, `linear1`, `linear2`, `norm3`.
    ffn: FeedForward,
}

impl DecoderLayer {
    fn load(vb: &Scope, cfg: &Config, points: usize) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::load(&vb.pp("self_attn"), cfg.d_model, cfg.num_heads)?,
            body: LayerBody::load(vb, cfg, points)?,
        })
    }

    /// `tgt + self_attn(tgt + pos, tgt)`, the input of `norm1`.
    fn self_attn_residual(&self, tgt: &Tensor, pos: &Tensor) -> Result<Tensor> {
        Ok((tgt + self.self_attn.forward(&(tgt + pos)?, tgt)?)?)
    }

    /// The whole layer on queries `tgt` with positions `pos`.
    fn forward(
        &self,
        tgt: &Tensor,
        pos: &Tensor,
        reference: &Tensor,
        memory: &Tensor,
        sampler: &Pseudo3dSampler,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let residual = self.self_attn_residual(tgt, pos)?;
        self.body
            .forward(&residual, pos, reference, memory, sampler)
    }
}

impl LayerBody {
    fn load(vb: &Scope, cfg: &Config, points: usize) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            norm1: LayerNorm::load(&vb.pp("norm1"), d)?,
            cross_attn: Pseudo3dAttn::load(&vb.pp("cross_attn"), cfg, points)?,
            ffn: FeedForward::load(vb, "norm2", "norm3", d, cfg.ffn_dim)?,
        })
    }

    /// The layer from `norm1`'s input `residual`; returns the queries and the view-mask logits.
    fn forward(
        &self,
        residual: &Tensor,
        pos: &Tensor,
        reference: &Tensor,
        memory: &Tensor,
        sampler: &Pseudo3dSampler,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let tgt = self.norm1.forward(residual)?;
        let values = self.cross_attn.project_values(memory)?;
        let (attended, mask_logits) =
            self.cross_attn
                .forward(&(&tgt + pos)?, reference, &values, sampler)?;
        Ok((self.ffn.forward(&(tgt + attended)?)?, mask_logits))
    }
}

/// A decoder's query positions and layers. The first layer's self-attention acts on the query
/// embedding alone, so its result (`norm1`'s input) depends on the weights only: it is computed
/// once here, or read as the folded form an ONNX export may hold instead
/// (`layers.0.self_attn_residual` `[n, d]`, with the positions as `query_pos` `[n, d]` or in
/// `query_embed.weight`; weights/README.md, "Folded forms").
#[derive(Clone, Debug)]
pub(super) struct DecoderStack {
    /// Query positions, `[n, d]`.
    pub pos: Tensor,
    /// The first layer after its self-attention, with that self-attention's result `[n, d]`
    /// (`None` without layers).
    first: Option<(LayerBody, Tensor)>,
    /// The other layers.
    rest: Vec<DecoderLayer>,
}

impl DecoderStack {
    /// `count` layers of `vb.layers` for `n` queries of `points` sampling points.
    pub(super) fn load(
        vb: &Scope,
        cfg: &Config,
        n: usize,
        count: usize,
        points: usize,
    ) -> Result<Self> {
        let d = cfg.d_model;
        let layers = vb.pp("layers");
        let first = layers.pp(0);
        let folded =
            count > 0 && first.has(FIRST_RESIDUAL) && !first.pp("self_attn").has("in_proj_weight");
        let (pos, first) = if folded {
            let pos = if vb.has(QUERY_POS) {
                vb.get(&[n, d], QUERY_POS)
            } else {
                split_queries(vb, n, d)?.0
            };
            let residual = first.get(&[n, d], FIRST_RESIDUAL);
            (pos, Some((LayerBody::load(&first, cfg, points)?, residual)))
        } else {
            let (pos, tgt) = split_queries(vb, n, d)?;
            let first = match count {
                0 => None,
                _ => {
                    let layer = DecoderLayer::load(&first, cfg, points)?;
                    let residual = layer
                        .self_attn_residual(&tgt.unsqueeze(0)?, &pos.unsqueeze(0)?)?
                        .squeeze(0)?;
                    Some((layer.body, residual))
                }
            };
            (pos, first)
        };
        let rest = (1..count)
            .map(|i| DecoderLayer::load(&layers.pp(i), cfg, points))
            .collect::<Result<_>>()?;
        Ok(Self { pos, first, rest })
    }

    /// Runs every layer on `copies` copies of the queries, calling `step` after each with the
    /// layer index and its output queries; `step` returns the references for the next layer.
    pub(super) fn forward(
        &self,
        copies: usize,
        reference: Tensor,
        memory: &Tensor,
        sampler: &Pseudo3dSampler,
        mut step: impl FnMut(usize, &Tensor, &Tensor, Option<Tensor>) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let Some((first, residual)) = &self.first else {
            return Ok(reference);
        };
        let (n, d) = self.pos.dims2()?;
        let batch = |t: &Tensor| -> Result<Tensor> {
            Ok(t.unsqueeze(0)?.broadcast_as((copies, n, d))?.contiguous()?)
        };
        let pos = batch(&self.pos)?;
        let (mut tgt, mask_logits) =
            first.forward(&batch(residual)?, &pos, &reference, memory, sampler)?;
        let mut reference = step(0, &tgt, &reference, mask_logits)?;
        for (i, layer) in self.rest.iter().enumerate() {
            let (t, mask_logits) = layer.forward(&tgt, &pos, &reference, memory, sampler)?;
            reference = step(i + 1, &t, &reference, mask_logits)?;
            tgt = t;
        }
        Ok(reference)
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
