//! Token geometry of each view: sine positions plus `level_embed[s]` (`pos` `[n, d]`), each
//! token's normalised pixel centre (`reference` `[n, 2]`, x = col, y = row), and the
//! `(rows, cols)` of each level, from which the samplers build their `raptr_kernels::ViewLayout`.
//! Implements weights/CONTRACT.md, section 3 ("Backbone and input projection"): the positional
//! encoding; and section 4 ("Cross-view encoder (enc_layers layers)"): token order, references.
//! Kernels: none; computed once at load, in plain Rust.

use crate::error::Result;

/// DETR's `PositionEmbeddingSine(d/2, 10000, normalize=True, scale=2π)` with Deformable DETR's
/// `-0.5` offset and eps 1e-6, for a `rows x cols` map: `[rows*cols * d]` row-major, channels
/// `cat(pos_y, pos_x)`.
pub fn sine_position(rows: usize, cols: usize, d: usize) -> Vec<f32> {
    let npf = d / 2;
    let (eps, scale) = (1e-6, 2.0 * std::f64::consts::PI);
    let dim_t: Vec<f64> = (0..npf)
        .map(|i| 10000f64.powf(2.0 * (i / 2) as f64 / npf as f64))
        .collect();
    let embed = |v: f64, i: usize| {
        if i.is_multiple_of(2) {
            (v / dim_t[i]).sin()
        } else {
            (v / dim_t[i]).cos()
        }
    };
    let mut out = Vec::with_capacity(rows * cols * d);
    for r in 0..rows {
        let y = (r as f64 + 0.5) / (rows as f64 + eps) * scale;
        for c in 0..cols {
            let x = (c as f64 + 0.5) / (cols as f64 + eps) * scale;
            out.extend((0..npf).map(|i| embed(y, i) as f32));
            out.extend((0..npf).map(|i| embed(x, i) as f32));
        }
    }
    out
}

/// The precomputed geometry of one view's tokens.
#[derive(Clone, Debug)]
pub(crate) struct ViewGeometry {
    /// `(rows, cols)` per level.
    pub levels: Vec<(usize, usize)>,
    /// Position of each token, level embedding included: `[n, d]` row-major.
    pub pos: Vec<f32>,
    /// Each token's own normalised pixel centre (x=col, y=row): `[n, 2]` row-major.
    pub reference: Vec<f32>,
}

impl ViewGeometry {
    pub(crate) fn new(
        levels: Vec<(usize, usize)>,
        level_embed: &[Vec<f32>],
        d: usize,
    ) -> Result<Self> {
        let mut pos = Vec::new();
        let mut reference = Vec::new();
        for (&(rows, cols), embed) in levels.iter().zip(level_embed) {
            let sine = sine_position(rows, cols, d);
            pos.extend(
                sine.chunks(d)
                    .flat_map(|token| token.iter().zip(embed).map(|(a, b)| a + b)),
            );
            for r in 0..rows {
                for c in 0..cols {
                    reference.push((c as f32 + 0.5) / cols as f32);
                    reference.push((r as f32 + 0.5) / rows as f32);
                }
            }
        }
        Ok(Self {
            levels,
            pos,
            reference,
        })
    }
}
