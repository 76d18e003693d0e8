//! Cross-view deformable encoder (contract section 4).

use candle_core::{Device, Tensor};
use candle_nn::ops::softmax_last_dim;
use raptr_kernels::{DeformSampling, ViewLayout};

use crate::config::Config;
use crate::error::Result;
use crate::nn::{LayerNorm, Linear};
use crate::position::ViewGeometry;
use crate::weights::Scope;

/// Deformable DETR's multi-scale deformable attention.
#[derive(Clone, Debug)]
struct MsDeformAttn {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
    heads: usize,
    levels: usize,
    points: usize,
}

/// Where the attention samples: the value view's levels, and `(cols, rows)` per level `[S, 2]`.
#[derive(Clone, Debug)]
struct ValueView {
    sampler: DeformSampling,
    normalizer: Tensor,
}

impl ValueView {
    fn new(levels: &[(usize, usize)]) -> Result<Self> {
        let layout = ViewLayout {
            levels: levels.to_vec(),
            col_axis: 0,
            row_axis: 1,
        };
        let norm: Vec<f32> = levels
            .iter()
            .flat_map(|&(r, c)| [c as f32, r as f32])
            .collect();
        Ok(Self {
            sampler: DeformSampling::new(vec![layout], 2)?,
            normalizer: Tensor::from_vec(norm, (1, 1, 1, levels.len(), 1, 2), &Device::Cpu)?,
        })
    }
}

impl MsDeformAttn {
    fn load(vb: &Scope, cfg: &Config) -> Self {
        let (d, m, s, p) = (cfg.d_model, cfg.num_heads, cfg.num_levels, cfg.enc_points);
        Self {
            sampling_offsets: Linear::load(&vb.pp("sampling_offsets"), d, m * s * p * 2),
            attention_weights: Linear::load(&vb.pp("attention_weights"), d, m * s * p),
            value_proj: Linear::load(&vb.pp("value_proj"), d, d),
            output_proj: Linear::load(&vb.pp("output_proj"), d, d),
            heads: m,
            levels: s,
            points: p,
        }
    }

    /// `query` `[B, n, d]` with `reference` `[n, 2]`, sampling `value` `[B, n_v, d]` laid out as
    /// `view`.
    fn forward(
        &self,
        query: &Tensor,
        reference: &Tensor,
        value: &Tensor,
        view: &ValueView,
    ) -> Result<Tensor> {
        let (b, n, d) = query.dims3()?;
        let (m, s, p) = (self.heads, self.levels, self.points);
        let v = self
            .value_proj
            .forward(value)?
            .reshape((b, value.dim(1)?, m, d / m))?;
        let offsets = self
            .sampling_offsets
            .forward(query)?
            .reshape((b, n, m, s, p, 2))?;
        let loc = offsets
            .broadcast_div(&view.normalizer)?
            .broadcast_add(&reference.reshape((1, n, 1, 1, 1, 2))?)?;
        let logits = self
            .attention_weights
            .forward(query)?
            .reshape((b, n, m, s * p))?;
        let weights = softmax_last_dim(&logits)?.reshape((b, n, m, s, p, 1))?;
        let out = view.sampler.forward(&v, &loc, &weights)?;
        self.output_proj.forward(&out)
    }
}

/// One encoder layer: both views attend to each other, then a residual LayerNorm and FFN.
#[derive(Clone, Debug)]
struct EncoderLayer {
    cross_attn: MsDeformAttn,
    norm1: LayerNorm,
    linear1: Linear,
    linear2: Linear,
    norm2: LayerNorm,
}

impl EncoderLayer {
    fn load(vb: &Scope, cfg: &Config) -> Self {
        let d = cfg.d_model;
        Self {
            cross_attn: MsDeformAttn::load(&vb.pp("cross_attn"), cfg),
            norm1: LayerNorm::load(&vb.pp("norm1"), d),
            linear1: Linear::load(&vb.pp("linear1"), d, cfg.ffn_dim),
            linear2: Linear::load(&vb.pp("linear2"), cfg.ffn_dim, d),
            norm2: LayerNorm::load(&vb.pp("norm2"), d),
        }
    }

    fn residual(&self, x: &Tensor, attended: &Tensor) -> Result<Tensor> {
        let x = self.norm1.forward(&(x + attended)?)?;
        let ffn = self.linear2.forward(&self.linear1.forward(&x)?.relu()?)?;
        self.norm2.forward(&(x + ffn)?)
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
            .map(|i| EncoderLayer::load(&vb.pp("layers").pp(i), cfg))
            .collect();
        Ok(Self {
            layers,
            hor_values: ValueView::new(&hor.levels)?,
            ver_values: ValueView::new(&ver.levels)?,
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
            let q_hor = x_hor.broadcast_add(&hor.pos)?;
            let q_ver = x_ver.broadcast_add(&ver.pos)?;
            let a_hor =
                layer
                    .cross_attn
                    .forward(&q_hor, &hor.reference, &x_ver, &self.ver_values)?;
            let a_ver =
                layer
                    .cross_attn
                    .forward(&q_ver, &ver.reference, &x_hor, &self.hor_values)?;
            x_hor = layer.residual(&x_hor, &a_hor)?;
            x_ver = layer.residual(&x_ver, &a_ver)?;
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
            let q = x.broadcast_add(&geom.pos)?;
            let a = layer
                .cross_attn
                .forward(&q, &geom.reference, &swapped, &self.hor_values)?;
            x = layer.residual(&x, &a)?;
            record(i, &x.narrow(0, 0, b)?, &x.narrow(0, b, b)?);
        }
        Ok((
            x.narrow(0, 0, b)?.contiguous()?,
            x.narrow(0, b, b)?.contiguous()?,
        ))
    }
}
