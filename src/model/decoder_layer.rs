//! The decoder layer both decoders stack: queries `[Bq, n, d]` through self-attention, pseudo-3D
//! cross-attention and FFN, each with a residual and LayerNorm; the iterative refinement
//! `R = σ(σ⁻¹(R) + Δ)`; and `DecoderStack`, the layers with the first self-attention (which
//! depends on the weights alone) computed once at load.
//! Implements weights/CONTRACT.md, section 7 ("Decoders"): the decoder layer.
//! Kernels: `raptr_kernels::attention` (through `nn::MultiheadAttention`),
//! `raptr_kernels::LayerNorm` (`norm1`), `raptr_kernels::FeedForward` (`norm2` to `norm3`), and
//! `raptr_kernels::DeformSampling` through `pseudo3d::Pseudo3dAttn`.

use super::nn::{values, FeedForward, LayerNorm, MultiheadAttention};
use super::pseudo3d::{Pseudo3dAttn, Pseudo3dSampler};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::weights::{Scope, FIRST_RESIDUAL, QUERY_POS};

/// `σ(x) = 1 / (exp(-x) + 1)`, in f32 as candle's sigmoid computes it.
pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / ((-x).exp() + 1.0)
}

/// `σ⁻¹(x) = log(max(x, 1e-5) / max(1 - x, 1e-5))` after clamping x to [0, 1].
fn inverse_sigmoid(x: f32) -> f32 {
    let x = x.clamp(0.0, 1.0);
    (x.max(1e-5) / (1.0 - x).max(1e-5)).ln()
}

/// Iterative refinement in place: `σ(σ⁻¹(reference) + delta)`.
pub(super) fn refine(reference: &mut [f32], delta: &[f32]) -> Result<()> {
    if reference.len() != delta.len() {
        return Err(Error::Input(format!(
            "refinement: {} references, {} offsets",
            reference.len(),
            delta.len()
        )));
    }
    for (r, &dr) in reference.iter_mut().zip(delta) {
        *r = sigmoid(inverse_sigmoid(*r) + dr);
    }
    Ok(())
}

/// `a + b` of two equal-length slices.
fn sum(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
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

/// What a decoder layer reads besides its queries: their positions, the references `[Bq, Q,
/// J, 3]` (with J), the memory `[B, n, d]` (with B) and the sampler.
struct Context<'a> {
    pos: &'a [f32],
    reference: (&'a [f32], usize),
    memory: (&'a [f32], usize),
    sampler: &'a Pseudo3dSampler,
}

impl DecoderLayer {
    fn load(vb: &Scope, cfg: &Config, points: usize) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::load(&vb.pp("self_attn"), cfg.d_model, cfg.num_heads)?,
            body: LayerBody::load(vb, cfg, points)?,
        })
    }

    /// `tgt + self_attn(tgt + pos, tgt)` of `batch` query sets, the input of `norm1`.
    fn self_attn_residual(&self, tgt: &[f32], pos: &[f32], batch: usize) -> Result<Vec<f32>> {
        let attended = self.self_attn.forward(&sum(tgt, pos), tgt, batch)?;
        Ok(sum(tgt, &attended))
    }

    /// The whole layer on `bq` query sets `tgt`.
    fn forward(
        &self,
        (tgt, bq): (&[f32], usize),
        context: &Context,
    ) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
        let residual = self.self_attn_residual(tgt, context.pos, bq)?;
        self.body.forward((&residual, bq), context)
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

    /// The layer from `norm1`'s input `residual` (`bq` query sets); returns the queries and
    /// the view-mask logits.
    fn forward(
        &self,
        (residual, bq): (&[f32], usize),
        context: &Context,
    ) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
        let tgt = self.norm1.forward(residual)?;
        let (memory, batch) = context.memory;
        let values = self.cross_attn.project_values(memory, batch)?;
        let (attended, mask_logits) = self.cross_attn.forward(
            (&sum(&tgt, context.pos), bq),
            context.reference,
            (&values, batch),
            context.sampler,
        )?;
        Ok((self.ffn.forward(&sum(&tgt, &attended))?, mask_logits))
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
    pub pos: Vec<f32>,
    /// Queries.
    pub n: usize,
    /// The first layer after its self-attention, with that self-attention's result `[n, d]`
    /// (`None` without layers).
    first: Option<(LayerBody, Vec<f32>)>,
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
                values(&vb.get(&[n, d], QUERY_POS))?
            } else {
                split_queries(vb, n, d)?.0
            };
            let residual = values(&first.get(&[n, d], FIRST_RESIDUAL))?;
            (pos, Some((LayerBody::load(&first, cfg, points)?, residual)))
        } else {
            let (pos, tgt) = split_queries(vb, n, d)?;
            let first = match count {
                0 => None,
                _ => {
                    let layer = DecoderLayer::load(&first, cfg, points)?;
                    let residual = layer.self_attn_residual(&tgt, &pos, 1)?;
                    Some((layer.body, residual))
                }
            };
            (pos, first)
        };
        let rest = (1..count)
            .map(|i| DecoderLayer::load(&layers.pp(i), cfg, points))
            .collect::<Result<_>>()?;
        Ok(Self {
            pos,
            n,
            first,
            rest,
        })
    }

    /// Runs every layer on `copies` copies of the queries against `memory` `[B, n_mem, d]`
    /// (with B; `copies` a multiple of it), from `reference` `[copies, n, J, 3]` (with J),
    /// calling `step` after each with the layer index, its output queries, the references and
    /// its view-mask logits; `step` returns the references for the next layer.
    pub(super) fn forward(
        &self,
        copies: usize,
        (reference, refs): (Vec<f32>, usize),
        memory: (&[f32], usize),
        sampler: &Pseudo3dSampler,
        mut step: impl FnMut(usize, &[f32], Vec<f32>, Option<Vec<f32>>) -> Result<Vec<f32>>,
    ) -> Result<Vec<f32>> {
        let Some((first, residual)) = &self.first else {
            return Ok(reference);
        };
        let pos = self.pos.repeat(copies);
        fn context<'a>(
            pos: &'a [f32],
            reference: &'a [f32],
            refs: usize,
            memory: (&'a [f32], usize),
            sampler: &'a Pseudo3dSampler,
        ) -> Context<'a> {
            Context {
                pos,
                reference: (reference, refs),
                memory,
                sampler,
            }
        }
        let queries = (&residual.repeat(copies)[..], copies);
        let (mut tgt, mask_logits) =
            first.forward(queries, &context(&pos, &reference, refs, memory, sampler))?;
        let mut reference = step(0, &tgt, reference, mask_logits)?;
        for (i, layer) in self.rest.iter().enumerate() {
            let (t, mask_logits) = layer.forward(
                (&tgt, copies),
                &context(&pos, &reference, refs, memory, sampler),
            )?;
            reference = step(i + 1, &t, reference, mask_logits)?;
            tgt = t;
        }
        Ok(reference)
    }
}

/// Splits an `nn.Embedding` `[n, 2d]` into `(pos, tgt)`, each `[n, d]` row-major.
pub(super) fn split_queries(vb: &Scope, n: usize, d: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    let embed = values(&vb.pp("query_embed").get(&[n, 2 * d], "weight"))?;
    let (mut pos, mut tgt) = (Vec::with_capacity(n * d), Vec::with_capacity(n * d));
    for row in embed.chunks(2 * d) {
        pos.extend_from_slice(&row[..d]);
        tgt.extend_from_slice(&row[d..]);
    }
    Ok((pos, tgt))
}

/// What a decoder layer leaves behind, for the stage recorder: row-major values with their
/// dims.
pub(crate) struct LayerOutput<'a> {
    /// Layer index.
    pub layer: usize,
    /// The refined references after the layer, `[B, N, K, 3]`.
    pub reference: (&'a [f32], [usize; 4]),
    /// Classification logits `[B, N]` (pose decoder only).
    pub score: Option<(&'a [f32], [usize; 2])>,
    /// The view-mask logits of the layer's cross-attention, `[Bq, Q, P, 2]`.
    pub mask_logits: Option<(&'a [f32], [usize; 4])>,
}
