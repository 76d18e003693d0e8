//! The hard view-selection mask (contract section 6) as a custom op.
//!
//! The model runs the same rule (`KeptViews`) inside `DeformSampling::projected_into` (masked),
//! wired in by `src/model/pseudo3d.rs` (weights/CONTRACT.md, section 6, "View selection mask
//! (when `view_selection`)"); `apply_view_mask` is the standalone op the tests hold it against.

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
        let mut out = weights.to_vec();
        if out.is_empty() {
            return Ok((CpuStorage::F32(out), l1.shape().clone()));
        }
        let levels = head_levels / l1.dims()[2];
        let per_row = head_levels * points * views;
        out.par_chunks_mut(per_row)
            .zip(logits.par_chunks(points * views))
            .for_each_init(KeptViews::default, |kept, (out, logit)| {
                kept.read(logit, views);
                for head in out.chunks_mut(levels * points * views) {
                    kept.apply(head, levels);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// The views each point of a query keeps (its logit `> 0`), read from the query's mask logits
/// `[P, V]`; the buffers are reused from query to query.
#[derive(Default)]
pub(crate) struct KeptViews {
    /// Whether each (point, view) is kept, `[P, V]`.
    keep: Vec<bool>,
    /// How many views each point keeps, `[P]`.
    per_point: Vec<usize>,
}

impl KeptViews {
    /// Reads one query's mask logits `[P, V]`.
    pub(crate) fn read(&mut self, logits: &[f32], views: usize) {
        self.keep.clear();
        self.keep.extend(logits.iter().map(|&l| l > 0.0));
        self.per_point.clear();
        self.per_point.extend(
            self.keep
                .chunks(views)
                .map(|k| k.iter().filter(|&&b| b).count()),
        );
    }

    /// Applies the rule to one head's softmaxed weights `[S, P, V]` (`levels` = S) in place:
    /// dropped weight moves to the point's kept views, the weight of a point with none to the
    /// head's pool, shared by every kept entry; a head with no kept entry becomes zeros.
    pub(crate) fn apply(&self, head: &mut [f32], levels: usize) {
        let views = self.keep.len() / self.per_point.len();
        let kept_per_head = levels * self.per_point.iter().sum::<usize>();
        if kept_per_head == 0 {
            head.fill(0.0);
            return;
        }
        let points = self.per_point.len();
        let pool: f32 = head
            .chunks(views)
            .enumerate()
            .filter(|(point, _)| self.per_point[point % points] == 0)
            .map(|(_, w)| w.iter().sum::<f32>())
            .sum();
        let share = pool / kept_per_head as f32;
        for (point, w) in head.chunks_mut(views).enumerate() {
            let p = point % points;
            let kept = self.per_point[p];
            let keep = &self.keep[p * views..][..views];
            let dropped: f32 = w
                .iter()
                .zip(keep)
                .filter(|(_, &k)| !k)
                .map(|(w, _)| w)
                .sum();
            for (w, &k) in w.iter_mut().zip(keep) {
                *w = if k {
                    *w + dropped / kept as f32 + share
                } else {
                    0.0
                };
            }
        }
    }
}
