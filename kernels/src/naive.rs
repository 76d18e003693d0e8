//! Naive scalar twins of the kernels, written straight from the contract's formulas in f64.
//!
//! They are slow on purpose: one location, one corner, one channel at a time, with the
//! `grid_sample` conversion spelled out (`g = 2u - 1`, `x = ((g + 1) * n - 1) / 2`).
//! Tests hold the fast kernels against them.

pub use crate::sampling::SamplingShape;
use crate::ViewLayout;

/// `grid_sample` of one channel at one normalised location; zero outside the map.
pub fn bilinear(
    img: impl Fn(usize, usize) -> f64,
    rows: usize,
    cols: usize,
    x: f64,
    y: f64,
) -> f64 {
    let gx = 2.0 * x - 1.0;
    let gy = 2.0 * y - 1.0;
    let px = ((gx + 1.0) * cols as f64 - 1.0) / 2.0;
    let py = ((gy + 1.0) * rows as f64 - 1.0) / 2.0;
    if !px.is_finite() || !py.is_finite() {
        return 0.0;
    }
    let x0 = px.floor();
    let y0 = py.floor();
    let mut total = 0.0;
    for (cx, cy) in [
        (x0, y0),
        (x0 + 1.0, y0),
        (x0, y0 + 1.0),
        (x0 + 1.0, y0 + 1.0),
    ] {
        let weight = (1.0 - (px - cx).abs()) * (1.0 - (py - cy).abs());
        let inside = cx >= 0.0 && cy >= 0.0 && cx <= (cols - 1) as f64 && cy <= (rows - 1) as f64;
        if inside {
            total += weight * img(cy as usize, cx as usize);
        }
    }
    total
}

/// Weighted multi-view, multi-level sampling; returns `[Bq, Q, M * Dh]` row-major.
pub fn deform_sampling(
    views: &[ViewLayout],
    shape: SamplingShape,
    value: &[f32],
    loc: &[f32],
    weights: &[f32],
) -> Vec<f32> {
    let SamplingShape {
        batch,
        query_batch,
        queries,
        heads,
        head_dim,
        points,
        loc_dim,
    } = shape;
    let levels = views[0].levels.len();
    let tokens: usize = views
        .iter()
        .flat_map(|v| &v.levels)
        .map(|(r, c)| r * c)
        .sum();
    let nviews = views.len();
    let mut out = vec![0f32; query_batch * queries * heads * head_dim];
    for bq in 0..query_batch {
        let b = bq / (query_batch / batch);
        for q in 0..queries {
            for m in 0..heads {
                for c in 0..head_dim {
                    let mut total = 0f64;
                    let mut start = 0;
                    for (v, view) in views.iter().enumerate() {
                        for (s, &(rows, cols)) in view.levels.iter().enumerate() {
                            let img = |r: usize, col: usize| {
                                let token = start + r * cols + col;
                                value[((b * tokens + token) * heads + m) * head_dim + c] as f64
                            };
                            for p in 0..points {
                                let point =
                                    (((bq * queries + q) * heads + m) * levels + s) * points + p;
                                let x = loc[point * loc_dim + view.col_axis] as f64;
                                let y = loc[point * loc_dim + view.row_axis] as f64;
                                let w = weights[point * nviews + v] as f64;
                                total += w * bilinear(img, rows, cols, x, y);
                            }
                            start += rows * cols;
                        }
                    }
                    out[((bq * queries + q) * heads + m) * head_dim + c] = total as f32;
                }
            }
        }
    }
    out
}

/// The locations `[Bq, Q, M, S, P, C]` and weights `[Bq, Q, M, S, P, V]` that a query
/// projection `[Bq, Q, M*S*P*C + M*S*P*V]` and reference points `[1 or Bq, Q, R, C]` stand
/// for: per head, `softmax` of its `S*P*V` logits, and `reference[p / (P/R)] +
/// offset / extent[s]` with `extent[s][axis]` the level's size along the axis (see
/// `DeformSampling::forward_projected`). Computed in f64.
pub fn project_points(
    views: &[ViewLayout],
    shape: SamplingShape,
    projected: &[f32],
    reference: &[f32],
    refs: usize,
) -> (Vec<f32>, Vec<f32>) {
    let SamplingShape {
        query_batch,
        queries,
        heads,
        points,
        loc_dim: c,
        ..
    } = shape;
    let (levels, v) = (views[0].levels.len(), views.len());
    let extent = |s: usize, axis: usize| {
        let along = views.iter().find_map(|view| {
            let (rows, cols) = view.levels[s];
            if view.col_axis == axis {
                Some(cols)
            } else if view.row_axis == axis {
                Some(rows)
            } else {
                None
            }
        });
        along.unwrap_or(1) as f64
    };
    let shared = reference.len() == queries * refs * c;
    let (per_head_loc, per_head_w) = (levels * points * c, levels * points * v);
    let mut loc = Vec::with_capacity(query_batch * queries * heads * per_head_loc);
    let mut weights = Vec::with_capacity(query_batch * queries * heads * per_head_w);
    for query in 0..query_batch * queries {
        let features = &projected[query * heads * (per_head_loc + per_head_w)..];
        let ref_query = if shared { query % queries } else { query };
        let refs_of_query = &reference[ref_query * refs * c..][..refs * c];
        for m in 0..heads {
            for i in 0..per_head_loc {
                let (s, p, axis) = (i / (points * c), i / c % points, i % c);
                let r = refs_of_query[p / (points / refs) * c + axis] as f64;
                let offset = features[m * per_head_loc + i] as f64;
                loc.push((r + offset / extent(s, axis)) as f32);
            }
            let logits = &features[heads * per_head_loc + m * per_head_w..][..per_head_w];
            let max = logits
                .iter()
                .map(|&l| l as f64)
                .fold(f64::NEG_INFINITY, f64::max);
            let total: f64 = logits.iter().map(|&l| (l as f64 - max).exp()).sum();
            weights.extend(
                logits
                    .iter()
                    .map(|&l| ((l as f64 - max).exp() / total) as f32),
            );
        }
    }
    (loc, weights)
}

/// The view-selection rule entry by entry: `weights` `[R, M, S, P, V]`, `logits` `[R, P, V]`.
pub fn view_mask(
    weights: &[f32],
    logits: &[f32],
    heads: usize,
    levels: usize,
    points: usize,
    views: usize,
) -> Vec<f32> {
    let per_row = heads * levels * points * views;
    let mut out = vec![0f32; weights.len()];
    for r in 0..weights.len() / per_row {
        let keep = |p: usize, v: usize| logits[(r * points + p) * views + v] > 0.0;
        let kept_views = |p: usize| (0..views).filter(|&v| keep(p, v)).count();
        let kept_entries: usize = levels * (0..points).map(kept_views).sum::<usize>();
        for m in 0..heads {
            let at = |s: usize, p: usize, v: usize| {
                r * per_row + ((m * levels + s) * points + p) * views + v
            };
            let mut pool = 0f64;
            for s in 0..levels {
                for p in 0..points {
                    if kept_views(p) == 0 {
                        pool += (0..views).map(|v| weights[at(s, p, v)] as f64).sum::<f64>();
                    }
                }
            }
            for s in 0..levels {
                for p in 0..points {
                    let dropped: f64 = (0..views)
                        .filter(|&v| !keep(p, v))
                        .map(|v| weights[at(s, p, v)] as f64)
                        .sum();
                    for v in 0..views {
                        if keep(p, v) {
                            let moved = dropped / kept_views(p) as f64;
                            let share = pool / kept_entries as f64;
                            out[at(s, p, v)] = (weights[at(s, p, v)] as f64 + moved + share) as f32;
                        }
                    }
                }
            }
        }
    }
    out
}

/// Direct convolution, one output at a time: `x` `[B, cin, rows, cols]`, `weight`
/// `[cout, cin, k, k]`; returns `[B, cout, out_rows, out_cols]` with bias added.
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    x: &[f32],
    batch: usize,
    (cin, rows, cols): (usize, usize, usize),
    weight: &[f32],
    bias: &[f32],
    (cout, k): (usize, usize),
    stride: usize,
    padding: usize,
) -> Vec<f32> {
    let out_rows = (rows + 2 * padding - k) / stride + 1;
    let out_cols = (cols + 2 * padding - k) / stride + 1;
    let mut out = Vec::with_capacity(batch * cout * out_rows * out_cols);
    for b in 0..batch {
        for o in 0..cout {
            for oy in 0..out_rows {
                for ox in 0..out_cols {
                    let mut acc = bias[o] as f64;
                    for c in 0..cin {
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * stride + ky) as isize - padding as isize;
                                let ix = (ox * stride + kx) as isize - padding as isize;
                                if iy < 0 || ix < 0 || iy as usize >= rows || ix as usize >= cols {
                                    continue;
                                }
                                let xv =
                                    x[((b * cin + c) * rows + iy as usize) * cols + ix as usize];
                                acc += weight[((o * cin + c) * k + ky) * k + kx] as f64 * xv as f64;
                            }
                        }
                    }
                    out.push(acc as f32);
                }
            }
        }
    }
    out
}

/// `nn.LayerNorm(d)` of each row of `x` `[rows, d]`: biased variance, in f64.
pub fn layer_norm(x: &[f32], weight: &[f32], bias: &[f32], eps: f64) -> Vec<f32> {
    let d = weight.len();
    x.chunks(d)
        .flat_map(|row| {
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
            let rstd = 1.0 / (var + eps).sqrt();
            row.iter()
                .zip(weight)
                .zip(bias)
                .map(move |((&v, &w), &b)| ((v as f64 - mean) * rstd * w as f64 + b as f64) as f32)
        })
        .collect()
}

/// `nn.Linear`: each row of `x` `[rows, d_in]` times `weight` `[d_out, d_in]` transposed, plus
/// `bias` `[d_out]`, in f64.
pub fn linear(x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32> {
    let d_in = weight.len() / bias.len();
    x.chunks(d_in)
        .flat_map(|row| {
            weight.chunks(d_in).zip(bias).map(move |(w, &b)| {
                let dot: f64 = row.iter().zip(w).map(|(&a, &w)| a as f64 * w as f64).sum();
                (dot + b as f64) as f32
            })
        })
        .collect()
}

/// `softmax(q k^T / sqrt(Dh)) v` per sample and head in f64, from `qk` `[B, L, 2d]` (each
/// token's query then key) and `v` `[B, L, d]`; `[B, L, d]`.
pub fn attention(qk: &[f32], v: &[f32], shape: crate::AttentionShape) -> Vec<f32> {
    let crate::AttentionShape {
        batch,
        len,
        heads,
        head_dim: dh,
    } = shape;
    let d = heads * dh;
    let mut out = vec![0f32; batch * len * d];
    for b in 0..batch {
        let at = |i: usize, c: usize| b * len * 2 * d + i * 2 * d + c;
        for h in 0..heads {
            for i in 0..len {
                let scores: Vec<f64> = (0..len)
                    .map(|j| {
                        (0..dh)
                            .map(|c| {
                                qk[at(i, h * dh + c)] as f64 * qk[at(j, d + h * dh + c)] as f64
                            })
                            .sum::<f64>()
                            / (dh as f64).sqrt()
                    })
                    .collect();
                let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let exp: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
                let total: f64 = exp.iter().sum();
                for c in 0..dh {
                    let sum: f64 = (0..len)
                        .map(|j| exp[j] / total * v[(b * len + j) * d + h * dh + c] as f64)
                        .sum();
                    out[(b * len + i) * d + h * dh + c] = sum as f32;
                }
            }
        }
    }
    out
}
