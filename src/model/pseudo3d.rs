//! The pseudo-3D deformable attention of both decoders: queries `[Bq, Q, d]` and 3D references
//! `[Bq, Q, J, 3]` sample both views' memory, horizontal at (u_x, u_z), vertical at (u_y, u_z);
//! out `[Bq, Q, d]` and, with `view_selection`, the view-mask logits `[Bq, Q, P, 2]`.
//! Implements weights/CONTRACT.md, section 5 ("Pseudo-3D deformable attention (the custom op)")
//! and section 6 ("View selection mask (when `view_selection`)"). Here: the linears, the view
//! mask's MLP and the two views' `raptr_kernels::ViewLayout` (`Pseudo3dSampler`). Offsets,
//! softmax, mask and bilinear sampling run in `raptr_kernels::DeformSampling::projected_into`
//! (kernels/src/sampling.rs; the mask rule: kernels/src/mask.rs).

use raptr_kernels::conv::MapBuffers;
use raptr_kernels::{DeformSampling, KernelPath, ViewLayout};

use super::nn::{Linear, Mlp};
use super::position::ViewGeometry;
use crate::config::Config;
use crate::error::Result;
use crate::weights::Scope;

/// The sampler of the pseudo-3D attention, one for both decoders: a `DeformSampling` over both
/// views' levels with 3D locations, the horizontal view read at (u_x, u_z), the vertical at
/// (u_y, u_z); offsets at level s are divided by `(W_s, H_s, D_s)` (the horizontal map's
/// columns, the vertical map's columns, the rows both share).
#[derive(Clone, Debug)]
pub(crate) struct Pseudo3dSampler {
    core: DeformSampling,
}

impl Pseudo3dSampler {
    pub(crate) fn new(hor: &ViewGeometry, ver: &ViewGeometry, kernels: KernelPath) -> Result<Self> {
        let views = vec![
            ViewLayout {
                levels: hor.levels.clone(),
                col_axis: 0,
                row_axis: 2,
            },
            ViewLayout {
                levels: ver.levels.clone(),
                col_axis: 1,
                row_axis: 2,
            },
        ];
        Ok(Self {
            core: DeformSampling::new(views, 3, kernels)?,
        })
    }
}

/// Pseudo-3D deformable attention with the optional view-selection mask.
#[derive(Clone, Debug)]
pub(super) struct Pseudo3dAttn {
    /// `sampling_offsets` and `attention_weights` as one product on the query.
    query_proj: Linear,
    value_proj: Linear,
    output_proj: Linear,
    view_mask: Option<Mlp>,
    heads: usize,
    points: usize,
}

const VIEWS: usize = 2;

impl Pseudo3dAttn {
    pub(super) fn load(vb: &Scope, cfg: &Config, points: usize) -> Result<Self> {
        let (d, m, s) = (cfg.d_model, cfg.num_heads, cfg.num_levels);
        let query_proj = Linear::stacked(
            vb,
            &[
                ("sampling_offsets", m * s * points * 3),
                ("attention_weights", m * s * points * VIEWS),
            ],
            d,
        )?;
        Ok(Self {
            query_proj,
            value_proj: Linear::load(&vb.pp("value_proj"), d, d)?,
            output_proj: Linear::load(&vb.pp("output_proj"), d, d)?,
            view_mask: cfg
                .view_selection
                .then(|| Mlp::load(&vb.pp("view_mask"), &[d, d, points * VIEWS]))
                .transpose()?,
            heads: m,
            points,
        })
    }

    /// `memory` `[batch, n_hor + n_ver, d]` -> values `[batch, n, M, Dh]` (row-major).
    pub(super) fn project_values(&self, memory: &[f32], batch: usize) -> Result<Vec<f32>> {
        let buffers = &mut MapBuffers::default();
        self.value_proj
            .forward((memory, batch), None, false, buffers)
    }

    /// `query` `[Bq, Q, d]`, `reference` `[Bq, Q, J, 3]` (point p uses reference `p / (P/J)`),
    /// `values` `[B, n, M, Dh]` from [`Self::project_values`] (`Bq` a multiple of `B`: each
    /// sample's values serve its `Bq / B` query sets). Returns the output `[Bq, Q, d]` and the
    /// view-mask logits `[Bq, Q, P, 2]`. Offsets, softmax and the view mask happen in the
    /// sampling kernel.
    pub(super) fn forward(
        &self,
        (query, bq): (&[f32], usize),
        (reference, refs): (&[f32], usize),
        (values, batch): (&[f32], usize),
        sampler: &Pseudo3dSampler,
    ) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
        let d = self.value_proj.dims().0;
        let q = query.len() / (bq * d).max(1);
        let buffers = &mut MapBuffers::default();
        let projected = self.query_proj.forward((query, bq), None, false, buffers)?;
        let features = self.query_proj.dims().1;
        // With the view mask, each query's features end with its mask logits `[P, 2]`.
        let mask_logits = match &self.view_mask {
            Some(mlp) => Some(mlp.forward(query)?),
            None => None,
        };
        let (projected, width) = match &mask_logits {
            Some(logits) => {
                let extra = self.points * VIEWS;
                let mut both = Vec::with_capacity(projected.len() + logits.len());
                for (p, l) in projected.chunks(features).zip(logits.chunks(extra)) {
                    both.extend_from_slice(p);
                    both.extend_from_slice(l);
                }
                (both, features + extra)
            }
            None => (projected, features),
        };
        let n = values.len() / (batch * d).max(1);
        let mut out = vec![0f32; bq * q * d];
        sampler
            .core
            .projected_into(
                (values, &[batch, n, self.heads, d / self.heads]),
                (&projected, &[bq, q, width]),
                (reference, &[bq, q, refs, 3]),
                mask_logits.is_some(),
                &mut out,
            )
            .map_err(|e| crate::error::Error::Input(format!("pseudo-3D attention: {e}")))?;
        let out = self.output_proj.forward((&out, bq), None, false, buffers)?;
        Ok((out, mask_logits))
    }
}
