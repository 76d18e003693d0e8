//! Cross-view deformable encoder (contract section 4).

use candle_core::Tensor;
use raptr_kernels::{DeformSampling, KernelPath, ViewLayout};

use super::nn::{FeedForward, Linear};
use super::position::ViewGeometry;
use crate::config::Config;
use crate::error::Result;
use crate::weights::Scope;

/// Deformable DETR's multi-scale deformable attention.
#[derive(Clone, Debug)]
struct MsDeformAttn {
    /// `sampling_offsets` and `attention_weights` as one product on the query.
    query_proj: Linear,
    value_proj: Linear,
    output_proj: Linear,
    heads: usize,
}

/// Where the attention samples: the value view's levels, offsets divided by each level's
/// `(cols, rows)`.
#[derive(Clone, Debug)]
struct ValueView {
    sampler: DeformSampling,
}

impl ValueView {
    fn new(levels: &[(usize, usize)], kernels: KernelPath) -> Result<Self> {
        let layout = ViewLayout {
            levels: levels.to_vec(),
            col_axis: 0,
            row_axis: 1,
        };
        Ok(Self {
            sampler: DeformSampling::new(vec![layout], 2, kernels)?,
        })
    }
}

impl MsDeformAttn {
    fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let (d, m, s, p) = (cfg.d_model, cfg.num_heads, cfg.num_levels, cfg.enc_points);
        let query_proj = Linear::stacked(
            vb,
            &[
                ("sampling_offsets", m * s * p * 2),
                ("attention_weights", m * s * p),
            ],
            d,
        )?;
        Ok(Self {
            query_proj,
            value_proj: Linear::load(&vb.pp("value_proj"), d, d)?,
            output_proj: Linear::load(&vb.pp("output_proj"), d, d)?,
            heads: m,
        })
    }

    /// The query projection's share of the positions `pos` `[n, d]`, `[1, n, F]`: the query
    /// is `x + pos`, so its projection is `x W^T + b` plus this constant.
    fn project_positions(&self, pos: &Tensor) -> Result<Tensor> {
        let projected = self.query_proj.without_bias().forward(pos)?;
        Ok(projected.unsqueeze(0)?)
    }

    /// `x + attn(x + pos)`: `x` `[B, n, d]` with reference points `[n, 2]` and its positions'
    /// projection ([`Self::project_positions`]), sampling `value` `[B, n_v, d]` laid out as
    /// `view`.
    fn forward(
        &self,
        x: &Tensor,
        pos_projected: &Tensor,
        reference: &Tensor,
        value: &Tensor,
        view: &ValueView,
    ) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let m = self.heads;
        let v = self
            .value_proj
            .forward(value)?
            .reshape((b, value.dim(1)?, m, d / m))?;
        // Offsets and logits in one product; softmax and locations happen in the kernel.
        let projected = self
            .query_proj
            .forward_fused(x, Some(pos_projected), false)?;
        let reference = reference.reshape((1, n, 1, 2))?;
        let out = view.sampler.forward_projected(&v, &projected, &reference)?;
        self.output_proj.forward_fused(&out, Some(x), false)
    }
}

/// One encoder layer: both views attend to each other, then a residual LayerNorm and FFN.
#[derive(Clone, Debug)]
struct EncoderLayer {
    cross_attn: MsDeformAttn,
    /// [`MsDeformAttn::project_positions`] of each view.
    hor_pos: Tensor,
    ver_pos: Tensor,
    /// `norm1`, `linear1`, `linear2`, `norm2`.
    ffn: FeedForward,
}

impl EncoderLayer {
    fn load(vb: &Scope, cfg: &Config, hor: &ViewGeometry, ver: &ViewGeometry) -> Result<Self> {
        let cross_attn = MsDeformAttn::load(&vb.pp("cross_attn"), cfg)?;
        Ok(Self {
            hor_pos: cross_attn.project_positions(&hor.pos)?,
            ver_pos: cross_attn.project_positions(&ver.pos)?,
            cross_attn,
            ffn: FeedForward::load(vb, "norm1", "norm2", cfg.d_model, cfg.ffn_dim)?,
        })
    }

    /// The norms and FFN after the attention; `attended` is `x + attn(x + pos)`.
    fn residual(&self, attended: &Tensor) -> Result<Tensor> {
        self.ffn.forward(attended)
    }
}

/// The stack of encoder layers with each view's geometry.
#[derive(Clone, Debug)]
pub(crate) struct Encoder {
    layers: Vec<EncoderLayer>,
    hor_values: ValueView,
    ver_values: ValueView,
}

impl Encoder {
    pub(crate) fn load(
        vb: &Scope,
        cfg: &Config,
        hor: &ViewGeometry,
        ver: &ViewGeometry,
    ) -> Result<Self> {
        let layers = (0..cfg.enc_layers)
            .map(|i| EncoderLayer::load(&vb.pp("layers").pp(i), cfg, hor, ver))
            .collect::<Result<_>>()?;
        Ok(Self {
            layers,
            hor_values: ValueView::new(&hor.levels, vb.kernels())?,
            ver_values: ValueView::new(&ver.levels, vb.kernels())?,
        })
    }

    /// Runs every layer on the tokens `[B, n_v, d]` of both views; `record` sees each layer's output.
    pub(crate) fn forward(
        &self,
        mut x_hor: Tensor,
        mut x_ver: Tensor,
        hor: &ViewGeometry,
        ver: &ViewGeometry,
        mut record: impl FnMut(usize, &Tensor, &Tensor),
    ) -> Result<(Tensor, Tensor)> {
        if hor.levels == ver.levels {
            return self.forward_stacked(x_hor, x_ver, hor, record);
        }
        for (i, layer) in self.layers.iter().enumerate() {
            let attn = &layer.cross_attn;
            let a_hor = attn.forward(
                &x_hor,
                &layer.hor_pos,
                &hor.reference,
                &x_ver,
                &self.ver_values,
            )?;
            let a_ver = attn.forward(
                &x_ver,
                &layer.ver_pos,
                &ver.reference,
                &x_hor,
                &self.hor_values,
            )?;
            x_hor = layer.residual(&a_hor)?;
            x_ver = layer.residual(&a_ver)?;
            record(i, &x_hor, &x_ver);
        }
        Ok((x_hor, x_ver))
    }

    /// The same layers when both views have one geometry: the views are stacked along the batch
    /// (`[hor; ver]` attending to `[ver; hor]`), halving the number of operations.
    fn forward_stacked(
        &self,
        x_hor: Tensor,
        x_ver: Tensor,
        geom: &ViewGeometry,
        mut record: impl FnMut(usize, &Tensor, &Tensor),
    ) -> Result<(Tensor, Tensor)> {
        let b = x_hor.dim(0)?;
        let mut x = Tensor::cat(&[&x_hor, &x_ver], 0)?;
        for (i, layer) in self.layers.iter().enumerate() {
            let swapped = Tensor::cat(&[x.narrow(0, b, b)?, x.narrow(0, 0, b)?], 0)?;
            let a = layer.cross_attn.forward(
                &x,
                &layer.hor_pos,
                &geom.reference,
                &swapped,
                &self.hor_values,
            )?;
            x = layer.residual(&a)?;
            record(i, &x.narrow(0, 0, b)?, &x.narrow(0, b, b)?);
        }
        Ok((
            x.narrow(0, 0, b)?.contiguous()?,
            x.narrow(0, b, b)?.contiguous()?,
        ))
    }
}
