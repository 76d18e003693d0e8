//! Scaled dot-product attention over short sequences (a decoder's self-attention among its
//! queries), per sample and head, straight on the projections' token-major rows.
//!
//! Through tensor operations, each head's queries, keys and values are first transposed out
//! of the rows the projections write (`[B, L, M * Dh]`) and the result transposed back, with a
//! batched product, a softmax and a second product between: seven operations and their
//! copies for a few thousand multiply-adds. Here one task per sample reads the rows in place.

use rayon::prelude::*;

use crate::error::ShapeError;
use crate::isa::{mul_add, KernelPath, Vectorized};
use crate::math;

/// Sizes of one attention call: `batch` samples of `len` tokens, `heads` heads of `head_dim`
/// channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttentionShape {
    /// Samples `B`.
    pub batch: usize,
    /// Tokens per sample `L`.
    pub len: usize,
    /// Heads `M`.
    pub heads: usize,
    /// Channels per head `Dh`.
    pub head_dim: usize,
}

/// `softmax(q k^T / sqrt(Dh)) v` of every sample and head, as PyTorch's
/// `nn.MultiheadAttention` computes it without masks: `qk` `[B, L, 2 d]` holds each token's
/// query then key (`d = M * Dh`, head-major), `v` `[B, L, d]` its value; the result is
/// `[B, L, d]`. The query is scaled before its products, as PyTorch does. An error when a
/// length does not fit `shape`.
pub fn attention(
    qk: &[f32],
    v: &[f32],
    shape: AttentionShape,
    path: KernelPath,
) -> Result<Vec<f32>, ShapeError> {
    let AttentionShape {
        batch,
        len,
        heads,
        head_dim,
    } = shape;
    let d = heads * head_dim;
    if qk.len() != batch * len * 2 * d || v.len() != batch * len * d {
        return Err(ShapeError::new(
            "attention",
            format!(
                "{} query-key and {} value values for {shape:?}",
                batch * len * 2 * d,
                batch * len * d
            ),
            format!("{} and {}", qk.len(), v.len()),
        ));
    }
    let mut out = vec![0f32; batch * len * d];
    if out.is_empty() {
        return Ok(out);
    }
    out.par_chunks_mut(len * d)
        .zip(qk.par_chunks(len * 2 * d).zip(v.par_chunks(len * d)))
        .for_each(|(out, (qk, v))| path.vectorize(Sample { qk, v, out, shape }));
    Ok(out)
}

/// One sample's attention, as work for [`KernelPath::vectorize`].
struct Sample<'a> {
    qk: &'a [f32],
    v: &'a [f32],
    out: &'a mut [f32],
    shape: AttentionShape,
}

impl Vectorized for Sample<'_> {
    type Output = ();

    #[inline(always)]
    fn run<const FMA: bool>(self) {
        let AttentionShape {
            len,
            heads,
            head_dim: dh,
            ..
        } = self.shape;
        let d = heads * dh;
        let scale = 1.0 / (dh as f32).sqrt();
        let mut scores = vec![0f32; len];
        let mut query = vec![0f32; dh];
        for h in 0..heads {
            let key = |j: usize| &self.qk[j * 2 * d + d + h * dh..][..dh];
            let value = |j: usize| &self.v[j * d + h * dh..][..dh];
            for i in 0..len {
                let q = &self.qk[i * 2 * d + h * dh..][..dh];
                query.iter_mut().zip(q).for_each(|(s, &q)| *s = q * scale);
                for (j, score) in scores.iter_mut().enumerate() {
                    let products = query.iter().zip(key(j));
                    *score = products.fold(0.0, |acc, (&q, &k)| mul_add::<FMA>(q, k, acc));
                }
                let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                scores.iter_mut().for_each(|s| *s = math::exp(*s - max));
                let inv = 1.0 / scores.iter().sum::<f32>();
                let out = &mut self.out[i * d + h * dh..][..dh];
                out.fill(0.0);
                for (j, &p) in scores.iter().enumerate() {
                    let p = p * inv;
                    for (o, &v) in out.iter_mut().zip(value(j)) {
                        *o = mul_add::<FMA>(p, v, *o);
                    }
                }
            }
        }
    }
}
