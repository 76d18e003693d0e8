//! Weighted bilinear sampling of a multi-view, multi-level value (the deformable attention core).
//!
//! Wired into the model by `src/model/pseudo3d.rs` (weights/CONTRACT.md, section 5, "Pseudo-3D
//! deformable attention (the custom op)"): two views, 3D locations projected onto each view's
//! (col, row), offsets, softmax and the view mask in `DeformSampling::projected_into` (masked);
//! and by `src/model/encoder.rs` (section 4): one view, 2D locations.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::isa::{mul_add, Isa, KernelPath, Vectorized};
use crate::mask::KeptViews;
use crate::math;
use crate::{as_f32, f32_slice};

/// The longest side of a level: pixel coordinates up to it are exact in f32 and in i32.
const MAX_SIDE: usize = 1 << 24;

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
    path: KernelPath,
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
    /// A sampler over `views` with `loc_dim`-dimensional locations, running the kernels of
    /// `path`. Every view must have the same number of levels (at least one), non-empty maps,
    /// and axes below `loc_dim`.
    pub fn new(views: Vec<ViewLayout>, loc_dim: usize, path: KernelPath) -> Result<Self> {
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
                if rows.max(cols) > MAX_SIDE {
                    candle_core::bail!(
                        "deform sampling: view {v} has a level {rows}x{cols}, more than \
                         {MAX_SIDE} along a side"
                    );
                }
                starts.push(tokens);
                tokens += rows * cols;
            }
            level_starts.push(starts);
        }
        if tokens > i32::MAX as usize {
            candle_core::bail!(
                "deform sampling: {tokens} value tokens, more than {} over all levels",
                i32::MAX
            );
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
            path,
        })
    }

    /// The kernel path the sampler runs.
    pub fn path(&self) -> KernelPath {
        self.path
    }

    /// The path the rows are compiled for: AVX2 + FMA (which every AVX-512 CPU has) on the
    /// AVX-512 path, where the taps' scalar selects compile to mask-register moves and the
    /// 16-channel gather gains nothing from wider registers (measured 10% slower).
    fn rows_path(&self) -> KernelPath {
        match self.path.isa() {
            Isa::Avx512 => KernelPath::new(Isa::Avx2).unwrap_or(self.path),
            _ => self.path,
        }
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
        self.run_projected(value, projected, reference, false)
    }

    /// [`DeformSampling::forward_projected`] with the hard view-selection mask
    /// ([`crate::apply_view_mask`]'s rule) applied to each head's softmaxed weights: each
    /// query's features end with its mask logits `[P, V]`, `projected` being
    /// `[Bq, Q, M*S*P*C + M*S*P*V + P*V]`.
    pub fn forward_projected_masked(
        &self,
        value: &Tensor,
        projected: &Tensor,
        reference: &Tensor,
    ) -> Result<Tensor> {
        self.run_projected(value, projected, reference, true)
    }

    /// [`DeformSampling::forward_projected`] (`masked`: its masked form) on row-major slices,
    /// each with its dims, written into `out` `[Bq, Q, M * Dh]` (every value): for a caller
    /// that keeps its buffers from one call to the next.
    pub fn projected_into(
        &self,
        (value, value_dims): (&[f32], &[usize]),
        (projected, projected_dims): (&[f32], &[usize]),
        (reference, reference_dims): (&[f32], &[usize]),
        masked: bool,
        out: &mut [f32],
    ) -> Result<()> {
        let (dims, refs) =
            self.projected_dims(value_dims, projected_dims, reference_dims, masked)?;
        let lengths = [
            ("value", value.len(), value_dims.iter().product()),
            (
                "projection",
                projected.len(),
                projected_dims.iter().product(),
            ),
            (
                "reference",
                reference.len(),
                reference_dims.iter().product(),
            ),
            ("output", out.len(), dims.output_shape().elem_count()),
        ];
        for (what, len, want) in lengths {
            if len != want {
                candle_core::bail!("deform sampling: {what} holds {len} values, its dims {want}");
            }
        }
        let points = Points::Projected {
            projected,
            features: projected_dims[2],
            reference,
            shared_reference: reference_dims[0] == 1,
            refs,
            masked,
        };
        self.run_into(dims, value, points, out);
        Ok(())
    }

    fn run_projected(
        &self,
        value: &Tensor,
        projected: &Tensor,
        reference: &Tensor,
        masked: bool,
    ) -> Result<Tensor> {
        let op = Projected {
            sampler: self,
            masked,
        };
        self.projected_dims(value.dims(), projected.dims(), reference.dims(), masked)?;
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

    /// The shape of a projected call (with the mask logits when `masked`) and the number R of
    /// reference points per query.
    fn projected_dims(
        &self,
        value: &[usize],
        projected: &[usize],
        reference: &[usize],
        masked: bool,
    ) -> Result<(SamplingShape, usize)> {
        let (s, c, v) = (self.levels(), self.loc_dim, self.views.len());
        let (batch, heads, head_dim) = self.value_dims(value)?;
        let &[query_batch, queries, features] = projected else {
            candle_core::bail!("deform sampling: projected must be [Bq, Q, F], got {projected:?}");
        };
        let per_point = heads * s * (c + v) + if masked { v } else { 0 };
        if per_point == 0 || features == 0 || !features.is_multiple_of(per_point) {
            let mask = if masked { " + the V mask logits" } else { "" };
            candle_core::bail!(
                "deform sampling: {features} projected features are not P x {per_point} \
                 (M={heads}, S={s}, C={c}, V={v}: M*S*(C+V){mask})"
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
        let mut out = vec![0f32; dims.output_shape().elem_count()];
        self.run_into(dims, value, points, &mut out);
        out
    }

    /// Writes every value of `out` (`[Bq, Q, M * Dh]`, as `dims` says).
    fn run_into(&self, dims: SamplingShape, value: &[f32], points: Points, out: &mut [f32]) {
        let (s, v, p, c) = (self.levels(), self.views.len(), dims.points, dims.loc_dim);
        let head_dim = dims.head_dim;
        if out.is_empty() {
            return;
        }
        let refs = match points {
            Points::Projected { refs, .. } => Some(refs),
            Points::Given { .. } => None,
        };
        let table = PointTable::new(self, p, refs);
        let chunks = table.chunks.len();
        let scratch = || Scratch {
            loc: vec![0f32; s * p * c],
            weights: vec![0f32; s * p * v],
            taps: vec![TapLanes::default(); chunks],
            kept: KeptViews::default(),
        };
        let call = Call {
            dims,
            value,
            points,
            table,
        };
        let path = self.rows_path();
        out.par_chunks_mut(head_dim)
            .enumerate()
            .for_each_init(scratch, |scratch, (row, acc)| {
                path.vectorize(RowJob {
                    sampler: self,
                    call: &call,
                    row,
                    scratch,
                    acc,
                })
            });
    }

    /// One (query, head) row `row = (bq * Q + q) * M + m` of the output: its points (given,
    /// or projected from the query), their taps, and the weighted sum of the value.
    #[inline(always)]
    fn row<const FMA: bool>(
        &self,
        call: &Call,
        row: usize,
        scratch: &mut Scratch,
        acc: &mut [f32],
    ) {
        let SamplingShape {
            batch,
            query_batch,
            queries,
            heads,
            head_dim,
            points: p,
            loc_dim: c,
        } = call.dims;
        let (s, v) = (self.levels(), self.views.len());
        let (m, query) = (row % heads, row / heads);
        let bq = query / queries;
        let (loc, weights) = match call.points {
            Points::Given { loc, weights } => (
                &loc[row * s * p * c..][..s * p * c],
                &weights[row * s * p * v..][..s * p * v],
            ),
            Points::Projected {
                projected,
                reference,
                features,
                shared_reference,
                refs,
                masked,
            } => {
                let ref_query = if shared_reference {
                    query % queries
                } else {
                    query
                };
                project(
                    &call.table,
                    &projected[query * features..][..features],
                    &reference[ref_query * refs * c..][..refs * c],
                    (m, heads),
                    &mut scratch.loc,
                    &mut scratch.weights,
                );
                if masked {
                    // The query's features end with its mask logits.
                    let logits = &projected[(query + 1) * features - p * v..][..p * v];
                    scratch.kept.read(logits, v);
                    scratch.kept.apply(&mut scratch.weights, s);
                }
                (&scratch.loc[..], &scratch.weights[..])
            }
        };
        let batch_stride = self.tokens * heads * head_dim;
        let sample = bq / (query_batch / batch);
        call.table.taps(loc, weights, &mut scratch.taps);
        let value = Value {
            data: &call.value[sample * batch_stride..][..batch_stride],
            token_stride: heads * head_dim,
            head: m * head_dim,
        };
        gather_by_width::<FMA>(&value, &scratch.taps, call.table.points, acc);
    }
}

/// One row of a call, as work for [`KernelPath::vectorize`].
struct RowJob<'a, 'b> {
    sampler: &'a DeformSampling,
    call: &'a Call<'a>,
    row: usize,
    scratch: &'b mut Scratch,
    acc: &'b mut [f32],
}

impl Vectorized for RowJob<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn run<const FMA: bool>(self) {
        self.sampler
            .row::<FMA>(self.call, self.row, self.scratch, self.acc)
    }
}

/// The inputs of one call, shared by its rows.
struct Call<'a> {
    dims: SamplingShape,
    value: &'a [f32],
    points: Points<'a>,
    table: PointTable,
}

/// A worker's buffers for the rows it runs.
struct Scratch {
    loc: Vec<f32>,
    weights: Vec<f32>,
    taps: Vec<TapLanes>,
    /// The views a query's points keep, for a masked call.
    kept: KeptViews,
}

/// Points computed side by side: eight fill an AVX2 register (the rows run on AVX2 at most).
const LANES: usize = 8;

/// What a call's rows share about their points, in the order of the taps (view, level, point):
/// where each point's coordinates and weight sit in a row's locations `[S, P, C]` and weights
/// `[S, P, V]`, and its level's size; and what a projected row needs to make its locations.
struct PointTable {
    /// Points of a row over all views and levels (`V * S * P`).
    points: usize,
    /// The points in runs of [`LANES`], the last padded with points that read entry 0.
    chunks: Vec<PointLanes>,
    /// Per location entry `[S, P, C]` of a projected call (none for given points): the
    /// reference coordinate it starts from (an index into a query's `[R, C]` reference points)
    /// and the level's size along its axis.
    reference_at: Vec<usize>,
    extent: Vec<f32>,
}

/// [`LANES`] points of a [`PointTable`].
#[derive(Clone, Copy, Default)]
struct PointLanes {
    x_at: [usize; LANES],
    y_at: [usize; LANES],
    weight_at: [usize; LANES],
    cols: [f32; LANES],
    rows: [f32; LANES],
    /// `cols - 1` and `rows - 1` (the last pixel), and the level's first token.
    last_col: [i32; LANES],
    last_row: [i32; LANES],
    first_token: [i32; LANES],
}

/// The four bilinear corners of [`LANES`] points: each corner's token (over all views and
/// levels) and weight.
#[derive(Clone, Copy, Default)]
struct TapLanes {
    tokens: [[i32; LANES]; 4],
    weights: [[f32; LANES]; 4],
}

impl PointTable {
    /// The table of `sampler`'s calls with `p` points per level and, for projected points,
    /// `refs` reference points a query (a multiple of which `p` is).
    fn new(sampler: &DeformSampling, p: usize, refs: Option<usize>) -> Self {
        let (s, c, v) = (sampler.levels(), sampler.loc_dim, sampler.views.len());
        let padding = PointLanes {
            cols: [1.0; LANES],
            rows: [1.0; LANES],
            ..Default::default()
        };
        let mut chunks = vec![padding; (v * s * p).div_ceil(LANES)];
        let mut n = 0;
        for (vi, view) in sampler.views.iter().enumerate() {
            for (si, &(rows, cols)) in view.levels.iter().enumerate() {
                for i in si * p..(si + 1) * p {
                    let (chunk, j) = (&mut chunks[n / LANES], n % LANES);
                    chunk.x_at[j] = i * c + view.col_axis;
                    chunk.y_at[j] = i * c + view.row_axis;
                    chunk.weight_at[j] = i * v + vi;
                    chunk.cols[j] = cols as f32;
                    chunk.rows[j] = rows as f32;
                    // Checked when the sampler was made: sides up to 2^24, all tokens up to
                    // i32::MAX.
                    chunk.last_col[j] = cols as i32 - 1;
                    chunk.last_row[j] = rows as i32 - 1;
                    chunk.first_token[j] = sampler.level_starts[vi][si] as i32;
                    n += 1;
                }
            }
        }
        let (mut reference_at, mut extent) = (Vec::new(), Vec::new());
        if let Some(refs) = refs {
            // `p` is a positive multiple of `refs` (checked with the call's shapes).
            let per_ref = (p / refs.max(1)).max(1);
            for extents in &sampler.extents {
                for point in 0..p {
                    for (axis, &e) in extents.iter().enumerate() {
                        reference_at.push(point / per_ref * c + axis);
                        extent.push(e);
                    }
                }
            }
        }
        Self {
            points: v * s * p,
            chunks,
            reference_at,
            extent,
        }
    }

    /// The four bilinear corners of every point of a row, from its locations `loc` `[S, P, C]`
    /// and weights `[S, P, V]`.
    ///
    /// Branch-free, [`LANES`] points side by side: whether a point or a corner falls off the
    /// map depends on the data, so an off-map corner reads a clamped pixel with weight 0.
    #[inline(always)]
    fn taps(&self, loc: &[f32], weights: &[f32], taps: &mut [TapLanes]) {
        // Each step a plain loop over the lanes, so that it compiles to vector instructions.
        for (chunk, out) in self.chunks.iter().zip(taps) {
            let (mut x, mut y, mut weight) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
            for j in 0..LANES {
                x[j] = loc[chunk.x_at[j]] * chunk.cols[j] - 0.5;
                y[j] = loc[chunk.y_at[j]] * chunk.rows[j] - 0.5;
                weight[j] = weights[chunk.weight_at[j]];
            }
            let (mut ix, mut iy) = ([0i32; LANES], [0i32; LANES]);
            for j in 0..LANES {
                // Outside by more than a pixel (floor below -1 or at the size), or NaN.
                let inside = (x[j] >= -1.0)
                    & (x[j] < chunk.cols[j])
                    & (y[j] >= -1.0)
                    & (y[j] < chunk.rows[j]);
                let (xj, yj) = if inside { (x[j], y[j]) } else { (0.0, 0.0) };
                weight[j] = if inside { weight[j] } else { 0.0 };
                let (fx, fy) = (xj.floor(), yj.floor());
                // SAFETY: `xj` and `yj` are finite, in [-1, cols) and [-1, rows), so their
                // floors are integers in [-1, cols - 1] and [-1, rows - 1], which an i32
                // holds (the map sizes are checked to fit one when the sampler is made).
                (ix[j], iy[j]) =
                    unsafe { (fx.to_int_unchecked::<i32>(), fy.to_int_unchecked::<i32>()) };
                // The fractions, in place of the coordinates.
                (x[j], y[j]) = (xj - fx, yj - fy);
            }
            let (mut xa, mut xb, mut wxa, mut wxb) =
                ([0; LANES], [0; LANES], [0.0; LANES], [0.0; LANES]);
            for j in 0..LANES {
                ((xa[j], wxa[j]), (xb[j], wxb[j])) = corners(ix[j], x[j], chunk.last_col[j]);
            }
            let (mut ya, mut yb, mut wya, mut wyb) =
                ([0; LANES], [0; LANES], [0.0; LANES], [0.0; LANES]);
            for j in 0..LANES {
                ((ya[j], wya[j]), (yb[j], wyb[j])) = corners(iy[j], y[j], chunk.last_row[j]);
            }
            for j in 0..LANES {
                let width = chunk.last_col[j] + 1;
                let row_a = chunk.first_token[j] + ya[j] * width;
                let row_b = chunk.first_token[j] + yb[j] * width;
                out.tokens[0][j] = row_a + xa[j];
                out.tokens[1][j] = row_a + xb[j];
                out.tokens[2][j] = row_b + xa[j];
                out.tokens[3][j] = row_b + xb[j];
            }
            for j in 0..LANES {
                out.weights[0][j] = weight[j] * (wxa[j] * wya[j]);
                out.weights[1][j] = weight[j] * (wxb[j] * wya[j]);
                out.weights[2][j] = weight[j] * (wxa[j] * wyb[j]);
                out.weights[3][j] = weight[j] * (wxb[j] * wyb[j]);
            }
        }
    }
}

/// The two corners along one axis whose last pixel is `last` around a point at
/// `floor + frac` (`floor >= -1`): each corner's pixel index, clamped onto the map, and its
/// bilinear weight, zero where the corner is off the map.
#[inline(always)]
fn corners(floor: i32, frac: f32, last: i32) -> ((i32, f32), (i32, f32)) {
    let low = if floor >= 0 { 1.0 - frac } else { 0.0 };
    let high = if floor < last { frac } else { 0.0 };
    ((floor.max(0), low), ((floor + 1).min(last), high))
}

/// Head `m`'s locations `[S, P, C]` and softmaxed weights `[S, P, V]` from one query's
/// `projected` features and its `reference` points `[R, C]`.
#[inline(always)]
fn project(
    table: &PointTable,
    projected: &[f32],
    reference: &[f32],
    (m, heads): (usize, usize),
    loc: &mut [f32],
    weights: &mut [f32],
) {
    let offsets = &projected[m * loc.len()..][..loc.len()];
    let logits = &projected[heads * loc.len() + m * weights.len()..][..weights.len()];
    // The largest logit and the exponentials, [`LANES`] at a time (a max ignoring NaN, in any
    // order, is the same), the last run padded.
    let mut lanes = [f32::NEG_INFINITY; LANES];
    for run in logits.chunks(LANES) {
        let mut l = [f32::NEG_INFINITY; LANES];
        l.iter_mut().zip(run).for_each(|(l, &r)| *l = r);
        for j in 0..LANES {
            lanes[j] = lanes[j].max(l[j]);
        }
    }
    let max = lanes.into_iter().fold(f32::NEG_INFINITY, f32::max);
    for (w, run) in weights.chunks_mut(LANES).zip(logits.chunks(LANES)) {
        let mut e = [0f32; LANES];
        e.iter_mut().zip(run).for_each(|(e, &r)| *e = r);
        for e in &mut e {
            *e = math::exp(*e - max);
        }
        w.iter_mut().zip(e).for_each(|(w, e)| *w = e);
    }
    let inv = 1.0 / weights.iter().sum::<f32>();
    weights.iter_mut().for_each(|w| *w *= inv);
    let along = table.reference_at.iter().zip(&table.extent);
    for ((l, &o), (&r, &e)) in loc.iter_mut().zip(offsets).zip(along) {
        *l = reference[r] + o / e;
    }
}

/// The value a row reads: one sample's tokens of `token_stride` floats, the row's head's
/// channels starting `head` floats into each.
struct Value<'a> {
    data: &'a [f32],
    token_stride: usize,
    head: usize,
}

/// `acc = Σ weight * value[token][head..][..Dh]` over the four corners of the first `points`
/// points of `taps`, the accumulator in registers for the usual head widths.
#[inline(always)]
fn gather_by_width<const FMA: bool>(
    value: &Value,
    taps: &[TapLanes],
    points: usize,
    out: &mut [f32],
) {
    #[inline(always)]
    fn fixed<const N: usize, const FMA: bool>(
        value: &Value,
        taps: &[TapLanes],
        points: usize,
        out: &mut [f32],
    ) {
        // One sum per corner of a point, so that each multiply-add need not wait for the one
        // before it.
        let mut acc = [[0f32; N]; 4];
        for (chunk, j) in each_point(taps, points) {
            for (k, acc) in acc.iter_mut().enumerate() {
                let at = chunk.tokens[k][j] as usize * value.token_stride + value.head;
                let src: &[f32; N] = value.data[at..at + N].try_into().expect("N channels");
                let w = chunk.weights[k][j];
                for (a, &s) in acc.iter_mut().zip(src) {
                    *a = mul_add::<FMA>(w, s, *a);
                }
            }
        }
        for (i, o) in out.iter_mut().enumerate() {
            *o = (acc[0][i] + acc[1][i]) + (acc[2][i] + acc[3][i]);
        }
    }
    match out.len() {
        16 => fixed::<16, FMA>(value, taps, points, out),
        32 => fixed::<32, FMA>(value, taps, points, out),
        dh => {
            out.fill(0.0);
            for (chunk, j) in each_point(taps, points) {
                for k in 0..4 {
                    let at = chunk.tokens[k][j] as usize * value.token_stride + value.head;
                    let w = chunk.weights[k][j];
                    for (a, &s) in out.iter_mut().zip(&value.data[at..at + dh]) {
                        *a = mul_add::<FMA>(w, s, *a);
                    }
                }
            }
        }
    }
}

/// The first `points` points of `taps` in order, as (their lanes, their lane). The caller's
/// loop body stays in the caller (a closure would be compiled without its target features).
#[inline(always)]
fn each_point(taps: &[TapLanes], points: usize) -> impl Iterator<Item = (&TapLanes, usize)> {
    taps.iter().enumerate().flat_map(move |(c, chunk)| {
        (0..LANES.min(points.saturating_sub(c * LANES))).map(move |j| (chunk, j))
    })
}

/// Where the points of a call come from.
#[derive(Clone, Copy)]
enum Points<'a> {
    /// Locations `[Bq, Q, M, S, P, C]` and weights `[Bq, Q, M, S, P, V]` as given.
    Given { loc: &'a [f32], weights: &'a [f32] },
    /// The query projection `[Bq, Q, F]` (`features` = F) and reference points
    /// `[1 or Bq, Q, R, C]`; when `masked`, each query's features end with its view-mask
    /// logits `[P, V]`.
    Projected {
        projected: &'a [f32],
        features: usize,
        reference: &'a [f32],
        shared_reference: bool,
        refs: usize,
        masked: bool,
    },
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

/// [`DeformSampling::forward_projected`] (and its masked twin when `masked`) as a custom op.
struct Projected<'a> {
    sampler: &'a DeformSampling,
    masked: bool,
}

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
        let (dims, _) =
            self.sampler
                .projected_dims(l1.dims(), l2.dims(), l3.dims(), self.masked)?;
        let mut out = vec![0f32; dims.output_shape().elem_count()];
        self.sampler.projected_into(
            (f32_slice(s1, l1, "deform sampling value")?, l1.dims()),
            (f32_slice(s2, l2, "deform sampling projection")?, l2.dims()),
            (f32_slice(s3, l3, "deform sampling reference")?, l3.dims()),
            self.masked,
            &mut out,
        )?;
        Ok((CpuStorage::F32(out), dims.output_shape()))
    }
}
