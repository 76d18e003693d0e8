//! The hard view-selection mask (contract section 6) as a custom op.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::{as_f32, f32_slice};

/// Applies the hard view-selection mask to softmaxed attention weights.
///
/// `weights` `[Bq, Q, M, S, P, V]`, `logits` `[Bq, Q, P, V]` (one mask per query and point,
/// shared by every head and level; a view is kept where its logit is `> 0`). Per head and level,
/// for each point: the weight of dropped views is split evenly over the point's kept views (for
/// V = 2: `[1,0]` moves the vertical weight onto the horizontal one, `[0,1]` the reverse). A point
/// with no kept view (`[0,0]`) gives its weight to the head's pool, which is split evenly over
/// every kept entry of the head (all levels, points and views), so each head still sums to what
/// it summed to before; a head with no kept entry is all zeros. Returns f32 `weights`' shape.
pub fn apply_view_mask(weights: &Tensor, logits: &Tensor) -> Result<Tensor> {
    mask_dims(weights.dims(), logits.dims())?;
    as_f32(weights)?.apply_op2_no_bwd(&as_f32(logits)?, &ViewMask)
}

struct ViewMask;

/// `(rows = Bq*Q, heads*levels, points, views)` after checking the shapes.
fn mask_dims(weights: &[usize], logits: &[usize]) -> Result<(usize, usize, usize, usize)> {
    let &[bq, q, m, s, p, v] = weights else {
        candle_core::bail!("view mask: weights must be [Bq, Q, M, S, P, V], got {weights:?}");
    };
    if logits != [bq, q, p, v] {
        candle_core::bail!("view mask: logits {logits:?}, expected {:?}", [bq, q, p, v]);
    }
    Ok((bq * q, m * s, p, v))
}

impl CustomOp2 for ViewMask {
    fn name(&self) -> &'static str {
        "raptr-view-mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, head_levels, points, views) = mask_dims(l1.dims(), l2.dims())?;
        let weights = f32_slice(s1, l1, "view mask weights")?;
        let logits = f32_slice(s2, l2, "view mask logits")?;
        let mut out = vec![0f32; weights.len()];
        if out.is_empty() {
            return Ok((CpuStorage::F32(out), l1.shape().clone()));
        }
        let levels = head_levels / l1.dims()[2];
        let per_row = head_levels * points * views;
        // Each worker's buffers for the rows it runs: whether each (point, view) is kept, and
        // how many views each point keeps.
        let scratch = || {
            (
                Vec::with_capacity(points * views),
                Vec::with_capacity(points),
            )
        };
        out.par_chunks_mut(per_row)
            .zip(weights.par_chunks(per_row))
            .zip(logits.par_chunks(points * views))
            .for_each_init(scratch, |(keep, kept_per_point), ((out, a), logit)| {
                keep.clear();
                keep.extend(logit.iter().map(|&l| l > 0.0));
                kept_per_point.clear();
                kept_per_point.extend(keep.chunks(views).map(|k| k.iter().filter(|&&b| b).count()));
                let kept_per_head = levels * kept_per_point.iter().sum::<usize>();
                if kept_per_head == 0 {
                    return; // every entry dropped: the head outputs zero
                }
                for (out, a) in out
                    .chunks_mut(levels * points * views)
                    .zip(a.chunks(levels * points * views))
                {
                    redistribute_head(a, keep, kept_per_point, kept_per_head, out);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// One head, `a` and `out` `[S, P, V]`: move dropped weight to kept views, pool dead points.
fn redistribute_head(
    a: &[f32],
    keep: &[bool],
    kept_per_point: &[usize],
    kept_per_head: usize,
    out: &mut [f32],
) {
    let views = keep.len() / kept_per_point.len();
    let mut pool = 0f32;
    for (point, a) in a.chunks(views).enumerate() {
        if kept_per_point[point % kept_per_point.len()] == 0 {
            pool += a.iter().sum::<f32>();
        }
    }
    let share = pool / kept_per_head as f32;
    for (point, (out, a)) in out.chunks_mut(views).zip(a.chunks(views)).enumerate() {
        let p = point % kept_per_point.len();
        let kept = kept_per_point[p];
        if kept == 0 {
            continue;
        }
        let keep = &keep[p * views..][..views];
        let dropped: f32 = a
            .iter()
            .zip(keep)
            .filter(|(_, &k)| !k)
            .map(|(w, _)| w)
            .sum();
        for ((o, &w), &k) in out.iter_mut().zip(a).zip(keep) {
            if k {
                *o = w + dropped / kept as f32 + share;
            }
        }
    }
}
