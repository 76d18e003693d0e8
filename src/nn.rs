//! The small layers the blocks are built from, each loaded from its weight scope.

use candle_core::{Module, Tensor, D};
use candle_nn::ops::softmax_last_dim;

use raptr_kernels::conv::{ConvGeometry, PackedConv};

use crate::error::Result;
use crate::weights::Scope;

/// PyTorch's LayerNorm, GroupNorm and BatchNorm default epsilon.
const NORM_EPS: f64 = 1e-5;

/// `nn.Linear(d_in, d_out)` with bias.
#[derive(Clone, Debug)]
pub(crate) struct Linear(candle_nn::Linear);

impl Linear {
    pub(crate) fn load(vb: &Scope, d_in: usize, d_out: usize) -> Self {
        Self(candle_nn::Linear::new(
            vb.get(&[d_out, d_in], "weight"),
            Some(vb.get(&[d_out], "bias")),
        ))
    }

    pub(crate) fn from_parts(weight: Tensor, bias: Tensor) -> Self {
        Self(candle_nn::Linear::new(weight, Some(bias)))
    }

    /// `x W^T + b` over the last dimension. Leading dimensions are flattened first, so that the
    /// product is one sgemm rather than one per batch entry.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let (lead, d_in) = dims.split_at(dims.len() - 1);
        if lead.len() <= 1 {
            return Ok(self.0.forward(x)?);
        }
        let rows: usize = lead.iter().product();
        let y = self.0.forward(&x.reshape((rows, d_in[0]))?)?;
        let mut out_dims = lead.to_vec();
        out_dims.push(y.dim(1)?);
        Ok(y.reshape(out_dims)?)
    }
}

/// `nn.LayerNorm(d)`.
#[derive(Clone, Debug)]
pub(crate) struct LayerNorm(candle_nn::LayerNorm);

impl LayerNorm {
    pub(crate) fn load(vb: &Scope, d: usize) -> Self {
        Self(candle_nn::LayerNorm::new(
            vb.get(&[d], "weight"),
            vb.get(&[d], "bias"),
            NORM_EPS,
        ))
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.0.forward(&x.contiguous()?)?)
    }
}

/// Linear layers with ReLU between them (`layers.{i}`).
#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    pub(crate) fn load(vb: &Scope, dims: &[usize]) -> Self {
        let vb = vb.pp("layers");
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::load(&vb.pp(i), w[0], w[1]))
            .collect();
        Self { layers }
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x)?;
            if i + 1 < self.layers.len() {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}

/// Loads a bias-free convolution `conv.weight` and folds its eval-mode BatchNorm
/// `bn.{weight,bias,running_mean,running_var}` into packed weights and a bias.
pub(crate) fn load_conv_bn(conv: &Scope, bn: &Scope, g: ConvGeometry) -> Result<PackedConv> {
    let w = conv.get(&[g.cout, g.cin, g.kernel, g.kernel], "weight");
    let gamma = bn.get(&[g.cout], "weight");
    let beta = bn.get(&[g.cout], "bias");
    let mean = bn.get(&[g.cout], "running_mean");
    let var = bn.get(&[g.cout], "running_var");
    let scale = (gamma / (var + NORM_EPS)?.sqrt()?)?;
    let weight = w.broadcast_mul(&scale.reshape((g.cout, 1, 1, 1))?)?;
    let bias = (beta - (mean * &scale)?)?;
    let packed = PackedConv::new(g, weight.flatten_all()?.to_vec1()?, bias.to_vec1()?);
    Ok(packed.expect("shapes checked by the store"))
}

/// `nn.Conv2d(cin, d, 1)` then `nn.GroupNorm(32, d)`: the input projection of one level.
#[derive(Clone, Debug)]
pub(crate) struct InputProj {
    conv_weight: Tensor,
    conv_bias: Tensor,
    norm: candle_nn::GroupNorm,
}

impl InputProj {
    pub(crate) fn load(vb: &Scope, cin: usize, d: usize) -> Result<Self> {
        let conv = vb.pp(0);
        let norm = vb.pp(1);
        let gn = candle_nn::GroupNorm::new(
            norm.get(&[d], "weight"),
            norm.get(&[d], "bias"),
            d,
            32,
            NORM_EPS,
        )?;
        Ok(Self {
            conv_weight: conv.get(&[d, cin, 1, 1], "weight"),
            conv_bias: conv.get(&[d], "bias").reshape((1, d, 1, 1))?,
            norm: gn,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x
            .conv2d(&self.conv_weight, 0, 1, 1, 1)?
            .broadcast_add(&self.conv_bias)?;
        Ok(self.norm.forward(&y)?)
    }
}

/// `nn.MultiheadAttention(d, M, batch_first=True)` without masks or dropout.
#[derive(Clone, Debug)]
pub(crate) struct MultiheadAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
}

impl MultiheadAttention {
    pub(crate) fn load(vb: &Scope, d: usize, heads: usize) -> Result<Self> {
        let w = vb.get(&[3 * d, d], "in_proj_weight");
        let b = vb.get(&[3 * d], "in_proj_bias");
        let part = |i: usize| -> Result<Linear> {
            Ok(Linear::from_parts(
                w.narrow(0, i * d, d)?,
                b.narrow(0, i * d, d)?,
            ))
        };
        Ok(Self {
            q: part(0)?,
            k: part(1)?,
            v: part(2)?,
            out: Linear::load(&vb.pp("out_proj"), d, d),
            heads,
        })
    }

    /// `query_key` `[B, L, d]` (queries and keys), `value` `[B, L, d]`.
    pub(crate) fn forward(&self, query_key: &Tensor, value: &Tensor) -> Result<Tensor> {
        let (b, l, d) = query_key.dims3()?;
        let dh = d / self.heads;
        let split = |x: Tensor| -> Result<Tensor> {
            Ok(x.reshape((b, l, self.heads, dh))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = (split(self.q.forward(query_key)?)? * (1.0 / (dh as f64).sqrt()))?;
        let k = split(self.k.forward(query_key)?)?;
        let v = split(self.v.forward(value)?)?;
        let att = softmax_last_dim(&q.matmul(&k.transpose(D::Minus2, D::Minus1)?)?)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, l, d))?;
        self.out.forward(&y)
    }
}
