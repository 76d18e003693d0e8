//! The pseudo-3D deformable attention of both decoders: queries `[Bq, Q, d]` and 3D references
//! `[Bq, Q, J, 3]` sample both views' memory, horizontal at (u_x, u_z), vertical at (u_y, u_z);
//! out `[Bq, Q, d]` and, with `view_selection`, the view-mask logits `[Bq, Q, P, 2]`.
//! Implements weights/CONTRACT.md, section 5 ("Pseudo-3D deformable attention (the custom op)")
//! and section 6 ("View selection mask (when `view_selection`)"). Here: the linears, the view
//! mask's MLP and the two views' `raptr_kernels::ViewLayout` (`Pseudo3dSampler`). Offsets,
//! softmax, mask and bilinear sampling run in `raptr_kernels::DeformSampling::forward_projected`
//! and `forward_projected_masked` (kernels/src/sampling.rs; the mask rule: kernels/src/mask.rs).

use candle_core::Tensor;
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

    /// `memory` `[B, n_hor + n_ver, d]` -> values `[B, n, M, Dh]`.
    pub(super) fn project_values(&self, memory: &Tensor) -> Result<Tensor> {
        let (b, n, d) = memory.dims3()?;
        Ok(self
            .value_proj
            .forward(memory)?
            .reshape((b, n, self.heads, d / self.heads))?)
    }

    /// `query` `[Bq, Q, d]`, `reference` `[Bq, Q, J, 3]` (point p uses reference `p / (P/J)`),
    /// `values` from [`Self::project_values`]. Returns the output and the view-mask logits
    /// `[Bq, Q, P, 2]`. Offsets, softmax and the view mask happen in the sampling kernel.
    pub(super) fn forward(
        &self,
        query: &Tensor,
        reference: &Tensor,
        values: &Tensor,
        sampler: &Pseudo3dSampler,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let (bq, q, _) = query.dims3()?;
        let projected = self.query_proj.forward(query)?;
        let reference = reference.contiguous()?;
        let (out, mask_logits) = match &self.view_mask {
            Some(mlp) => {
                let logits = mlp.forward(query)?;
                let projected = Tensor::cat(&[&projected, &logits], 2)?;
                let out = sampler
                    .core
                    .forward_projected_masked(values, &projected, &reference)?;
                (out, Some(logits.reshape((bq, q, self.points, VIEWS))?))
            }
            None => (
                sampler
                    .core
                    .forward_projected(values, &projected, &reference)?,
                None,
            ),
        };
        Ok((self.output_proj.forward(&out)?, mask_logits))
    }
}
