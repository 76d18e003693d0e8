//! Weighted bilinear sampling of a multi-view, multi-level value (the deformable attention core).

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::{as_f32, f32_slice};

/// One view of the sampled value: the `(rows, cols)` of each level, and which coordinates of a
/// sampling location run along the view's columns and rows.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ViewLayout {
    /// `(rows, cols)` per level, in the order the levels are stored.
    pub levels: Vec<(usize, usize)>,
    /// Index of the location coordinate that runs along the columns (x).
    pub col_axis: usize,
    /// Index of the location coordinate that runs along the rows (y).
    pub row_axis: usize,
}

/// The sampling core of both deformable attentions.
///
/// Inputs (checked by [`DeformSampling::forward`]):
/// - `value` `[B, n, M, Dh]`: the views one after the other, each view's levels flattened
///   row-major in order (`n` = [`DeformSampling::tokens`]);
/// - `loc` `[Bq, Q, M, S, P, C]`: normalised locations (C coordinates, `C` = `loc_dim`);
/// - `weights` `[Bq, Q, M, S, P, V]`: one weight per point and view.
///
/// `Bq` is a multiple of `B`: query batch `i` reads value batch `i / (Bq / B)` (the joint decoder
/// refines every pose of a sample against that sample's memory). The result is
/// `[Bq, Q, M * Dh]`, head-major: `out[.., m*Dh + c] = Σ_{s,p,v} w * bilinear(value_v,s,m,c, loc)`.
///
/// Bilinear sampling follows `grid_sample` (bilinear, zeros, `align_corners=False`): a
/// coordinate `u` on an axis of `n` bins sits at pixel `u*n - 0.5`; a corner outside the map,
/// and a location that is not finite, contributes zero.
#[derive(Clone, Debug)]
pub struct DeformSampling {
    views: Vec<ViewLayout>,
    loc_dim: usize,
    /// First token of each view's levels, `level_starts[v][s]`.
    level_starts: Vec<Vec<usize>>,
    tokens: usize,
}

/// Sizes of one sampling call (see [`DeformSampling`] for their meaning).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SamplingShape {
    /// Value batch `B`.
    pub batch: usize,
    /// Query batch `Bq` (a multiple of `B`).
    pub query_batch: usize,
    /// Queries per batch `Q`.
    pub queries: usize,
    /// Heads `M`.
    pub heads: usize,
    /// Channels per head `Dh`.
    pub head_dim: usize,
    /// Points per head and level `P`.
    pub points: usize,
    /// Location dimension `C`.
    pub loc_dim: usize,
}

impl DeformSampling {
    /// A sampler over `views` with `loc_dim`-dimensional locations. Every view must have the same
    /// number of levels (at least one), non-empty maps, and axes below `loc_dim`.
    pub fn new(views: Vec<ViewLayout>, loc_dim: usize) -> Result<Self> {
        let Some(first) = views.first() else {
            candle_core::bail!("deform sampling: at least one view is needed");
        };
        let levels = first.levels.len();
        if levels == 0 {
            candle_core::bail!("deform sampling: a view needs at least one level");
        }
        let mut level_starts = Vec::with_capacity(views.len());
        let mut tokens = 0;
        for (v, view) in views.iter().enumerate() {
            if view.levels.len() != levels {
                candle_core::bail!(
                    "deform sampling: view {v} has {} levels, view 0 has {levels}",
                    view.levels.len()
                );
            }
            if view.col_axis >= loc_dim || view.row_axis >= loc_dim {
                candle_core::bail!(
                    "deform sampling: view {v} axes ({}, {}) exceed the location dim {loc_dim}",
                    view.col_axis,
                    view.row_axis
                );
            }
            let mut starts = Vec::with_capacity(levels);
            for &(rows, cols) in &view.levels {
                if rows == 0 || cols == 0 {
                    candle_core::bail!(
                        "deform sampling: view {v} has an empty level {rows}x{cols}"
                    );
                }
                starts.push(tokens);
                tokens += rows * cols;
            }
            level_starts.push(starts);
        }
        Ok(Self {
            views,
            loc_dim,
            level_starts,
            tokens,
        })
    }

    /// Number of value tokens over all views and levels.
    pub fn tokens(&self) -> usize {
        self.tokens
    }

    /// Number of levels per view.
    pub fn levels(&self) -> usize {
        self.views[0].levels.len()
    }

    /// The views, as given.
    pub fn views(&self) -> &[ViewLayout] {
        &self.views
    }

    /// Dimension of a sampling location.
    pub fn loc_dim(&self) -> usize {
        self.loc_dim
    }

    /// Checks the shapes, converts to f32 and runs the kernel. See the type's docs for shapes.
    pub fn forward(&self, value: &Tensor, loc: &Tensor, weights: &Tensor) -> Result<Tensor> {
        self.dims(value.dims(), loc.dims(), weights.dims())?;
        as_f32(value)?.apply_op3_no_bwd(&as_f32(loc)?, &as_f32(weights)?, self)
    }

    fn dims(&self, value: &[usize], loc: &[usize], weights: &[usize]) -> Result<SamplingShape> {
        let (s, c, v) = (self.levels(), self.loc_dim, self.views.len());
        let &[batch, tokens, heads, head_dim] = value else {
            candle_core::bail!("deform sampling: value must be [B, n, M, Dh], got {value:?}");
        };
        if tokens != self.tokens {
            candle_core::bail!(
                "deform sampling: value has {tokens} tokens, layout {}",
                self.tokens
            );
        }
        let &[query_batch, queries, lh, ls, points, lc] = loc else {
            candle_core::bail!("deform sampling: loc must be [Bq, Q, M, S, P, C], got {loc:?}");
        };
        if lh != heads || ls != s || lc != c {
            candle_core::bail!("deform sampling: loc {loc:?} does not fit M={heads}, S={s}, C={c}");
        }
        if weights != [query_batch, queries, heads, s, points, v] {
            candle_core::bail!(
                "deform sampling: weights {weights:?}, expected {:?}",
                [query_batch, queries, heads, s, points, v]
            );
        }
        if batch == 0 || query_batch % batch != 0 {
            candle_core::bail!(
                "deform sampling: query batch {query_batch} is not a multiple of value batch {batch}"
            );
        }
        Ok(SamplingShape {
            batch,
            query_batch,
            queries,
            heads,
            head_dim,
            points,
            loc_dim: c,
        })
    }

    fn run(&self, dims: SamplingShape, value: &[f32], loc: &[f32], weights: &[f32]) -> Vec<f32> {
        let SamplingShape {
            batch,
            query_batch,
            queries,
            heads,
            head_dim,
            points,
            loc_dim: c,
        } = dims;
        let levels = self.levels();
        let v = self.views.len();
        let per_sample = query_batch / batch;
        let batch_stride = self.tokens * heads * head_dim;
        let mut out = vec![0f32; query_batch * queries * heads * head_dim];
        out.par_chunks_mut(head_dim)
            .enumerate()
            .for_each(|(row, acc)| {
                // row = (bq * Q + q) * M + m
                let m = row % heads;
                let bq = row / (heads * queries);
                let value_b = &value[(bq / per_sample) * batch_stride..][..batch_stride];
                for s in 0..levels {
                    for p in 0..points {
                        let point = (row * levels + s) * points + p;
                        let l = &loc[point * c..][..c];
                        let w = &weights[point * v..][..v];
                        for (vi, view) in self.views.iter().enumerate() {
                            if w[vi] == 0.0 {
                                continue;
                            }
                            let (rows, cols) = view.levels[s];
                            let grid = Grid {
                                value: value_b,
                                start: self.level_starts[vi][s],
                                rows,
                                cols,
                                heads,
                                head: m,
                            };
                            grid.accumulate(l[view.col_axis], l[view.row_axis], w[vi], acc);
                        }
                    }
                }
            });
        out
    }
}

/// One head of one level of one view's value, `[rows, cols, M, Dh]` inside the sample's tokens.
struct Grid<'a> {
    value: &'a [f32],
    start: usize,
    rows: usize,
    cols: usize,
    heads: usize,
    head: usize,
}

impl Grid<'_> {
    /// `acc += weight * bilinear(self, (x, y))` with normalised (x, y).
    fn accumulate(&self, x: f32, y: f32, weight: f32, acc: &mut [f32]) {
        let px = x * self.cols as f32 - 0.5;
        let py = y * self.rows as f32 - 0.5;
        if !px.is_finite() || !py.is_finite() {
            return;
        }
        let (fx, fy) = (px.floor(), py.floor());
        let (wx, wy) = (px - fx, py - fy);
        // Outside by more than a pixel: all four corners are off the map.
        if fx < -1.0 || fy < -1.0 || fx >= self.cols as f32 || fy >= self.rows as f32 {
            return;
        }
        let (x0, y0) = (fx as isize, fy as isize);
        let corners = [
            (x0, y0, (1.0 - wx) * (1.0 - wy)),
            (x0 + 1, y0, wx * (1.0 - wy)),
            (x0, y0 + 1, (1.0 - wx) * wy),
            (x0 + 1, y0 + 1, wx * wy),
        ];
        let dh = acc.len();
        for (cx, cy, cw) in corners {
            if cx < 0 || cy < 0 || cx as usize >= self.cols || cy as usize >= self.rows {
                continue;
            }
            let token = self.start + cy as usize * self.cols + cx as usize;
            let src = &self.value[(token * self.heads + self.head) * dh..][..dh];
            let w = weight * cw;
            for (a, &s) in acc.iter_mut().zip(src) {
                *a += w * s;
            }
        }
    }
}

impl CustomOp3 for DeformSampling {
    fn name(&self) -> &'static str {
        "raptr-deform-sampling"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = self.dims(l1.dims(), l2.dims(), l3.dims())?;
        let value = f32_slice(s1, l1, "deform sampling value")?;
        let loc = f32_slice(s2, l2, "deform sampling loc")?;
        let weights = f32_slice(s3, l3, "deform sampling weights")?;
        let out = self.run(dims, value, loc, weights);
        let shape = Shape::from((dims.query_batch, dims.queries, dims.heads * dims.head_dim));
        Ok((CpuStorage::F32(out), shape))
    }
}
