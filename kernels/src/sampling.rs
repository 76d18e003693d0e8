//! Weighted bilinear sampling of a multi-view, multi-level value (the deformable attention core).

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::microkernel::Microkernel;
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
    /// Size of each level along each location axis, `extents[s][axis]` (1 on an axis no view
    /// spans): the divisor of a projected offset.
    extents: Vec<Vec<f32>>,
    tokens: usize,
    kernel: Microkernel,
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
        let extents = (0..levels)
            .map(|s| {
                (0..loc_dim)
                    .map(|axis| {
                        let along = views.iter().find_map(|v| {
                            let (rows, cols) = v.levels[s];
                            (v.col_axis == axis)
                                .then_some(cols)
                                .or((v.row_axis == axis).then_some(rows))
                        });
                        along.unwrap_or(1) as f32
                    })
                    .collect()
            })
            .collect();
        Ok(Self {
            views,
            loc_dim,
            level_starts,
            extents,
            tokens,
            kernel: Microkernel::best(),
        })
    }

    /// The same sampler on another microkernel; `None` when this CPU cannot run it.
    pub fn with_microkernel(self, kernel: Microkernel) -> Option<Self> {
        kernel.runs_here().then_some(Self { kernel, ..self })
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

    /// The attention core straight from the query projection, with the softmax and the
    /// locations computed in the kernel:
    ///
    /// - `projected` `[Bq, Q, M*S*P*C + M*S*P*V]`: the raw sampling offsets `[M, S, P, C]` then
    ///   the attention logits `[M, S*P*V]` of each query (one `Linear` on the query);
    /// - `reference` `[1 or Bq, Q, R, C]`: reference points, point p using `p / (P/R)`.
    ///
    /// Per head, the weights are `softmax` over its `S*P*V` logits and the locations
    /// `reference + offset / extent[s]`, with `extent[s]` the level's size along each axis
    /// (columns along a view's column axis, rows along its row axis, from the first view that
    /// spans it). Then as [`DeformSampling::forward`].
    pub fn forward_projected(
        &self,
        value: &Tensor,
        projected: &Tensor,
        reference: &Tensor,
    ) -> Result<Tensor> {
        self.projected_dims(value.dims(), projected.dims(), reference.dims())?;
        let op = Projected(self);
        as_f32(value)?.apply_op3_no_bwd(&as_f32(projected)?, &as_f32(reference)?, &op)
    }

    /// `(B, M, Dh)` of a value `[B, n, M, Dh]` that fits the layout.
    fn value_dims(&self, value: &[usize]) -> Result<(usize, usize, usize)> {
        let &[batch, tokens, heads, head_dim] = value else {
            candle_core::bail!("deform sampling: value must be [B, n, M, Dh], got {value:?}");
        };
        if tokens != self.tokens {
            candle_core::bail!(
                "deform sampling: value has {tokens} tokens, layout {}",
                self.tokens
            );
        }
        Ok((batch, heads, head_dim))
    }

    fn check_batches(batch: usize, query_batch: usize) -> Result<()> {
        if batch == 0 || !query_batch.is_multiple_of(batch) {
            candle_core::bail!(
                "deform sampling: query batch {query_batch} is not a multiple of value batch {batch}"
            );
        }
        Ok(())
    }

    /// The shape of a projected call and the number R of reference points per query.
    fn projected_dims(
        &self,
        value: &[usize],
        projected: &[usize],
        reference: &[usize],
    ) -> Result<(SamplingShape, usize)> {
        let (s, c, v) = (self.levels(), self.loc_dim, self.views.len());
        let (batch, heads, head_dim) = self.value_dims(value)?;
        let &[query_batch, queries, features] = projected else {
            candle_core::bail!("deform sampling: projected must be [Bq, Q, F], got {projected:?}");
        };
        let per_point = heads * s * (c + v);
        if per_point == 0 || features == 0 || !features.is_multiple_of(per_point) {
            candle_core::bail!(
                "deform sampling: {features} projected features are not P x {per_point} \
                 (M={heads}, S={s}, C={c}, V={v})"
            );
        }
        let points = features / per_point;
        let fits = match reference {
            &[rb, rq, r, rc] => {
                (rb == 1 || rb == query_batch)
                    && rq == queries
                    && r > 0
                    && points.is_multiple_of(r)
                    && rc == c
            }
            _ => false,
        };
        if !fits {
            candle_core::bail!(
                "deform sampling: reference {reference:?} does not fit [1 or {query_batch}, \
                 {queries}, R, {c}] with {points} points a multiple of R"
            );
        }
        Self::check_batches(batch, query_batch)?;
        let shape = SamplingShape {
            batch,
            query_batch,
            queries,
            heads,
            head_dim,
            points,
            loc_dim: c,
        };
        Ok((shape, reference[2]))
    }

    fn dims(&self, value: &[usize], loc: &[usize], weights: &[usize]) -> Result<SamplingShape> {
        let (s, c, v) = (self.levels(), self.loc_dim, self.views.len());
        let (batch, heads, head_dim) = self.value_dims(value)?;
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
        Self::check_batches(batch, query_batch)?;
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

    fn run(&self, dims: SamplingShape, value: &[f32], points: Points) -> Vec<f32> {
        let SamplingShape {
            batch,
            query_batch,
            queries,
            heads,
            head_dim,
            points: p,
            loc_dim: c,
        } = dims;
        let (s, v) = (self.levels(), self.views.len());
        let per_sample = query_batch / batch;
        let batch_stride = self.tokens * heads * head_dim;
        let mut out = vec![0f32; query_batch * queries * heads * head_dim];
        let scratch = || (vec![0f32; s * p * c], vec![0f32; s * p * v]);
        out.par_chunks_mut(head_dim).enumerate().for_each_init(
            scratch,
            |(loc_buf, weight_buf), (row, acc)| {
                // row = (bq * Q + q) * M + m
                let (m, query) = (row % heads, row / heads);
                let bq = query / queries;
                let (loc, weights) = match points {
                    Points::Given { loc, weights } => (
                        &loc[row * s * p * c..][..s * p * c],
                        &weights[row * s * p * v..][..s * p * v],
                    ),
                    Points::Projected {
                        projected,
                        reference,
                        shared_reference,
                        refs,
                    } => {
                        let features = heads * s * p * (c + v);
                        let ref_query = if shared_reference {
                            query % queries
                        } else {
                            query
                        };
                        self.project(
                            &projected[query * features..][..features],
                            &reference[ref_query * refs * c..][..refs * c],
                            (m, heads, p),
                            loc_buf,
                            weight_buf,
                        );
                        (&loc_buf[..], &weight_buf[..])
                    }
                };
                let row = Row {
                    value: &value[(bq / per_sample) * batch_stride..][..batch_stride],
                    head: m,
                    heads,
                    points: p,
                    loc,
                    weights,
                };
                match self.kernel {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: `Avx512` is only chosen where the CPU has AVX-512F.
                    Microkernel::Avx512 => unsafe { self.sample_avx512(&row, acc) },
                    _ => self.sample(&row, acc),
                }
            },
        );
        out
    }

    /// Head `m`'s locations `[S, P, C]` and softmaxed weights `[S, P, V]` from one query's
    /// `projected` features and its `reference` points `[R, C]`.
    fn project(
        &self,
        projected: &[f32],
        reference: &[f32],
        (m, heads, p): (usize, usize, usize),
        loc: &mut [f32],
        weights: &mut [f32],
    ) {
        let (s, c) = (self.levels(), self.loc_dim);
        let per_ref = p / (reference.len() / c);
        let offsets = &projected[m * s * p * c..][..s * p * c];
        let logits = &projected[heads * s * p * c + m * weights.len()..][..weights.len()];
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        for (w, &l) in weights.iter_mut().zip(logits) {
            *w = (l - max).exp();
            sum += *w;
        }
        weights.iter_mut().for_each(|w| *w /= sum);
        for (i, (l, &o)) in loc.iter_mut().zip(offsets).enumerate() {
            let (level, point, axis) = (i / (p * c), i / c % p, i % c);
            *l = reference[point / per_ref * c + axis] + o / self.extents[level][axis];
        }
    }

    /// # Safety
    /// The CPU has AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn sample_avx512(&self, row: &Row, acc: &mut [f32]) {
        self.sample(row, acc)
    }

    /// `acc = Σ_{s,p,v} w * bilinear(value, loc)` for one (query, head) row.
    #[inline(always)]
    fn sample(&self, row: &Row, acc: &mut [f32]) {
        let (c, v) = (self.loc_dim, self.views.len());
        for (s, (locs, weights)) in row
            .loc
            .chunks(row.points * c)
            .zip(row.weights.chunks(row.points * v))
            .enumerate()
        {
            for (l, w) in locs.chunks(c).zip(weights.chunks(v)) {
                for (vi, view) in self.views.iter().enumerate() {
                    if w[vi] == 0.0 {
                        continue;
                    }
                    let (rows, cols) = view.levels[s];
                    let grid = Grid {
                        value: row.value,
                        start: self.level_starts[vi][s],
                        rows,
                        cols,
                        heads: row.heads,
                        head: row.head,
                    };
                    grid.accumulate(l[view.col_axis], l[view.row_axis], w[vi], acc);
                }
            }
        }
    }
}

/// Where the points of a call come from.
#[derive(Clone, Copy)]
enum Points<'a> {
    /// Locations `[Bq, Q, M, S, P, C]` and weights `[Bq, Q, M, S, P, V]` as given.
    Given { loc: &'a [f32], weights: &'a [f32] },
    /// The query projection `[Bq, Q, F]` and reference points `[1 or Bq, Q, R, C]`.
    Projected {
        projected: &'a [f32],
        reference: &'a [f32],
        shared_reference: bool,
        refs: usize,
    },
}

/// One (query, head) row: its sample's value, its points' locations `[S, P, C]` and weights
/// `[S, P, V]`.
struct Row<'a> {
    value: &'a [f32],
    head: usize,
    heads: usize,
    points: usize,
    loc: &'a [f32],
    weights: &'a [f32],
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
    #[inline(always)]
    fn accumulate(&self, x: f32, y: f32, weight: f32, acc: &mut [f32]) {
        let px = x * self.cols as f32 - 0.5;
        let py = y * self.rows as f32 - 0.5;
        // Outside by more than a pixel (floor below -1 or at the size): all four corners are
        // off the map. NaN fails every comparison, so it returns here too.
        let inside = |p: f32, n: usize| p >= -1.0 && p < n as f32;
        if !inside(px, self.cols) || !inside(py, self.rows) {
            return;
        }
        let (fx, fy) = (px.floor(), py.floor());
        let (wx, wy) = (px - fx, py - fy);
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
        let out = self.run(dims, value, Points::Given { loc, weights });
        Ok((CpuStorage::F32(out), dims.output_shape()))
    }
}

impl SamplingShape {
    fn output_shape(&self) -> Shape {
        Shape::from((self.query_batch, self.queries, self.heads * self.head_dim))
    }
}

/// [`DeformSampling::forward_projected`] as a custom op.
struct Projected<'a>(&'a DeformSampling);

impl CustomOp3 for Projected<'_> {
    fn name(&self) -> &'static str {
        "raptr-deform-sampling-projected"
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
        let (dims, refs) = self.0.projected_dims(l1.dims(), l2.dims(), l3.dims())?;
        let points = Points::Projected {
            projected: f32_slice(s2, l2, "deform sampling projection")?,
            reference: f32_slice(s3, l3, "deform sampling reference")?,
            shared_reference: l3.dims()[0] == 1,
            refs,
        };
        let value = f32_slice(s1, l1, "deform sampling value")?;
        let out = self.0.run(dims, value, points);
        Ok((CpuStorage::F32(out), dims.output_shape()))
    }
}
