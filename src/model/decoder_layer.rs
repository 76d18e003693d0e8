//! The decoder layer both decoders stack (contract section 7): self-attention, pseudo-3D
//! cross-attention and FFN; and the iterative refinement of references.

use candle_core::Tensor;
use candle_nn::ops::sigmoid;

use super::nn::{LayerNorm, Linear, MultiheadAttention};
use super::pseudo3d::{DecoderGeometry, Pseudo3dAttn};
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
pub(super) struct DecoderLayer {
    /// `None` for a first layer whose self-attention came folded (see [`DecoderStack`]).
    self_attn: Option<MultiheadAttention>,
    norm1: LayerNorm,
    cross_attn: Pseudo3dAttn,
    norm2: LayerNorm,
    linear1: Linear,
    linear2: Linear,
    norm3: LayerNorm,
}

impl DecoderLayer {
    fn load(vb: &Scope, cfg: &Config, points: usize, with_self_attn: bool) -> Result<Self> {
        let d = cfg.d_model;
        let self_attn = if with_self_attn {
            Some(MultiheadAttention::load(
                &vb.pp("self_attn"),
                d,
                cfg.num_heads,
            )?)
        } else {
            None
        };
        Ok(Self {
            self_attn,
            norm1: LayerNorm::load(&vb.pp("norm1"), d),
            cross_attn: Pseudo3dAttn::load(&vb.pp("cross_attn"), cfg, points)?,
            norm2: LayerNorm::load(&vb.pp("norm2"), d),
            linear1: Linear::load(&vb.pp("linear1"), d, cfg.ffn_dim)?,
            linear2: Linear::load(&vb.pp("linear2"), cfg.ffn_dim, d)?,
            norm3: LayerNorm::load(&vb.pp("norm3"), d),
        })
    }

    /// `tgt + self_attn(tgt + pos, tgt)`, the input of `norm1`.
    fn self_attn_residual(&self, tgt: &Tensor, pos: &Tensor) -> Result<Tensor> {
        let self_attn = self
            .self_attn
            .as_ref()
            .expect("only a folded first layer has no self-attention, and it is never asked");
        Ok((tgt + self_attn.forward(&(tgt + pos)?, tgt)?)?)
    }

    /// The whole layer on queries `tgt` with positions `pos`.
    pub(super) fn forward(
        &self,
        tgt: &Tensor,
        pos: &Tensor,
        reference: &Tensor,
        memory: &Tensor,
        geom: &DecoderGeometry,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let residual = self.self_attn_residual(tgt, pos)?;
        self.forward_from(&residual, pos, reference, memory, geom)
    }

    /// The layer after its self-attention, from `norm1`'s input `residual`.
    pub(super) fn forward_from(
        &self,
        residual: &Tensor,
        pos: &Tensor,
        reference: &Tensor,
        memory: &Tensor,
        geom: &DecoderGeometry,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let tgt = self.norm1.forward(residual)?;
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

/// A decoder's query positions and layers. The first layer's self-attention acts on the query
/// embedding alone, so its result (`norm1`'s input) depends on the weights only: it is computed
/// once here, or read as the folded form an ONNX export may hold instead
/// (`layers.0.self_attn_residual` `[n, d]`, with the positions as `query_pos` `[n, d]` or in
/// `query_embed.weight`; weights/README.md, "Folded forms").
#[derive(Clone, Debug)]
pub(super) struct DecoderStack {
    /// Query positions, `[n, d]`.
    pub pos: Tensor,
    /// The first layer's `norm1` input, `[n, d]` (`None` without layers).
    first_residual: Option<Tensor>,
    layers: Vec<DecoderLayer>,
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
        let layer = |i: usize, with_self_attn| {
            DecoderLayer::load(&vb.pp("layers").pp(i), cfg, points, with_self_attn)
        };
        let first = vb.pp("layers").pp(0);
        let folded =
            count > 0 && first.has(FIRST_RESIDUAL) && !first.pp("self_attn").has("in_proj_weight");
        if folded {
            let pos = if vb.has(QUERY_POS) {
                vb.get(&[n, d], QUERY_POS)
            } else {
                split_queries(vb, n, d)?.0
            };
            let first_residual = Some(first.get(&[n, d], FIRST_RESIDUAL));
            let layers = (0..count).map(|i| layer(i, i > 0)).collect::<Result<_>>()?;
            return Ok(Self {
                pos,
                first_residual,
                layers,
            });
        }
        let (pos, tgt) = split_queries(vb, n, d)?;
        let layers: Vec<DecoderLayer> =
            (0..count).map(|i| layer(i, true)).collect::<Result<_>>()?;
        let first_residual = match layers.first() {
            Some(l) => Some(
                l.self_attn_residual(&tgt.unsqueeze(0)?, &pos.unsqueeze(0)?)?
                    .squeeze(0)?,
            ),
            None => None,
        };
        Ok(Self {
            pos,
            first_residual,
            layers,
        })
    }

    /// Runs every layer on `copies` copies of the queries, calling `step` after each with the
    /// layer index and its output queries; `step` returns the references for the next layer.
    pub(super) fn forward(
        &self,
        copies: usize,
        mut reference: Tensor,
        memory: &Tensor,
        geom: &DecoderGeometry,
        mut step: impl FnMut(usize, &Tensor, &Tensor, Option<Tensor>) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let (n, d) = self.pos.dims2()?;
        let batch = |t: &Tensor| -> Result<Tensor> {
            Ok(t.unsqueeze(0)?.broadcast_as((copies, n, d))?.contiguous()?)
        };
        let pos = batch(&self.pos)?;
        let mut tgt: Option<Tensor> = None;
        for (i, layer) in self.layers.iter().enumerate() {
            let (t, mask_logits) = match (&tgt, &self.first_residual) {
                (Some(t), _) => layer.forward(t, &pos, &reference, memory, geom)?,
                (None, Some(r)) => {
                    layer.forward_from(&batch(r)?, &pos, &reference, memory, geom)?
                }
                (None, None) => unreachable!("a stack with layers has its first residual"),
            };
            reference = step(i, &t, &reference, mask_logits)?;
            tgt = Some(t);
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
