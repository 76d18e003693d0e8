//! The small layers the blocks are built from, each loaded from its weight scope: `Linear` (alone
//! or several stacked into one product), `Mlp`, `LayerNorm`, the fused `FeedForward`,
//! `MultiheadAttention`, and `load_conv_bn` (a convolution with its eval BatchNorm folded in).
//! No section of weights/CONTRACT.md of its own: the PyTorch modules that section 3 ("Backbone
//! and input projection"), section 4 ("Cross-view encoder (enc_layers layers)") and section 7
//! ("Decoders") name, with PyTorch's eps 1e-5. Kernels: `raptr_kernels::conv::PackedConv` (a
//! linear as a 1x1 convolution, bias, residual and ReLU fused), `raptr_kernels::LayerNorm`,
//! `raptr_kernels::FeedForward`, `raptr_kernels::attention` with `raptr_kernels::AttentionShape`.

use candle_core::Tensor;

use raptr_kernels::conv::{ConvGeometry, FeatureMap, MapBuffers, PackedConv};
use raptr_kernels::{attention, AttentionShape, KernelPath, ShapeError};

use crate::error::{at_run, Result};
use crate::weights::{with_host_f32, Scope};

/// A tensor's row-major f32 values (a weight, or an input at the model's edge).
pub(super) fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1()?)
}

/// PyTorch's LayerNorm, GroupNorm and BatchNorm default epsilon.
pub(super) const NORM_EPS: f64 = 1e-5;

/// `nn.Linear(d_in, d_out)` with bias, packed as a 1x1 convolution over the tokens so that
/// bias, residual and ReLU fuse into the product (the kernels' [`PackedConv`]).
#[derive(Clone, Debug)]
pub(crate) struct Linear(PackedConv);

impl Linear {
    pub(crate) fn load(vb: &Scope, d_in: usize, d_out: usize) -> Result<Self> {
        let bias = vb.get(&[d_out], "bias").to_vec1::<f32>()?;
        let packed = vb.with_f32(&[d_out, d_in], "weight", |w| {
            PackedConv::new(linear(d_in, d_out), w, &bias, vb.kernels())
        })?;
        Ok(Self(packed.map_err(|e| vb.defect(e))?))
    }

    /// From `weight` `[d_out, d_in]` and `bias` `[d_out]` of `vb`, packed for its kernels.
    pub(crate) fn from_parts(vb: &Scope, weight: &Tensor, bias: &Tensor) -> Result<Self> {
        let (d_out, d_in) = weight.dims2()?;
        let bias = bias.to_vec1::<f32>()?;
        let packed = with_host_f32(weight, |w| {
            PackedConv::new(linear(d_in, d_out), w, &bias, vb.kernels())
        })?;
        Ok(Self(packed.map_err(|e| vb.defect(e))?))
    }

    /// The linears `vb.{name}` of `parts` (name, outputs), all reading one input, as one product
    /// whose outputs are theirs side by side.
    pub(crate) fn stacked(vb: &Scope, parts: &[(&str, usize)], d_in: usize) -> Result<Self> {
        let weights: Vec<Tensor> = parts
            .iter()
            .map(|(name, d_out)| vb.pp(name).get(&[*d_out, d_in], "weight"))
            .collect();
        let biases: Vec<Tensor> = parts
            .iter()
            .map(|(name, d_out)| vb.pp(name).get(&[*d_out], "bias"))
            .collect();
        Self::from_parts(vb, &Tensor::cat(&weights, 0)?, &Tensor::cat(&biases, 0)?)
    }

    /// `(d_in, d_out)`.
    pub(crate) fn dims(&self) -> (usize, usize) {
        let g = self.0.geometry();
        (g.cin, g.cout)
    }

    /// `x W^T` without the bias.
    pub(crate) fn without_bias(&self) -> Self {
        Self(self.0.without_bias())
    }

    /// `relu?(x W^T + b + residual?)` on the rows of `x` `[batch, rows, d_in]` (row-major,
    /// with its batch), in memory from `buffers`; `residual` `[batch or 1, rows, d_out]`,
    /// with its batch (1: every sample adds it). The one computation of a linear layer.
    pub(crate) fn forward(
        &self,
        (x, batch): (&[f32], usize),
        residual: Option<(&[f32], usize)>,
        relu: bool,
        buffers: &mut MapBuffers,
    ) -> Result<Vec<f32>> {
        let g = self.0.geometry();
        let misfit = at_run("a linear layer");
        // [B, 1, rows per B, channels]: a map whose batch the residual may broadcast over.
        fn map(
            data: &[f32],
            batch: usize,
            channels: usize,
        ) -> std::result::Result<FeatureMap<&[f32]>, ShapeError> {
            let rows = data.len() / (batch * channels).max(1);
            FeatureMap::from_nhwc(data, [batch, 1, rows, channels])
        }
        let x_map = map(x, batch, g.cin).map_err(&misfit)?;
        let r_map = match residual {
            Some((r, r_batch)) => Some(map(r, r_batch, g.cout).map_err(&misfit)?),
            None => None,
        };
        let y = self
            .0
            .forward_with(&x_map, r_map, relu, 0, buffers)
            .map_err(&misfit)?;
        Ok(y.into_nhwc())
    }
}

/// A linear layer's geometry: a 1x1 convolution.
fn linear(d_in: usize, d_out: usize) -> ConvGeometry {
    ConvGeometry {
        cin: d_in,
        cout: d_out,
        kernel: 1,
        stride: 1,
        padding: 0,
    }
}

/// `nn.LayerNorm(d)` over the last dimension.
#[derive(Clone, Debug)]
pub(crate) struct LayerNorm(raptr_kernels::LayerNorm);

impl LayerNorm {
    pub(crate) fn load(vb: &Scope, d: usize) -> Result<Self> {
        let weight = vb.get(&[d], "weight").to_vec1::<f32>()?;
        let bias = vb.get(&[d], "bias").to_vec1::<f32>()?;
        let norm = raptr_kernels::LayerNorm::new(weight, bias, NORM_EPS as f32, vb.kernels())
            .map_err(|e| vb.defect(e))?;
        Ok(Self(norm))
    }

    /// The normalised rows of `x` `[.., d]`.
    pub(crate) fn forward(&self, x: &[f32]) -> Result<Vec<f32>> {
        self.0.forward(x).map_err(at_run("a LayerNorm"))
    }
}

/// A layer's feed-forward block, `norm_out(x + linear2(relu(linear1(x))))` with
/// `x = norm_in(input)`, fused per chunk of tokens (the kernels' [`FeedForward`]).
///
/// [`FeedForward`]: raptr_kernels::FeedForward
#[derive(Clone, Debug)]
pub(crate) struct FeedForward(raptr_kernels::FeedForward);

impl FeedForward {
    /// `vb.{norm_in}`, `vb.linear1`, `vb.linear2`, `vb.{norm_out}` of a layer `d` wide with
    /// `ffn_dim` hidden values.
    pub(crate) fn load(
        vb: &Scope,
        norm_in: &str,
        norm_out: &str,
        d: usize,
        ffn_dim: usize,
    ) -> Result<Self> {
        let block = raptr_kernels::FeedForward::new(
            LayerNorm::load(&vb.pp(norm_in), d)?.0,
            Linear::load(&vb.pp("linear1"), d, ffn_dim)?.0,
            Linear::load(&vb.pp("linear2"), ffn_dim, d)?.0,
            LayerNorm::load(&vb.pp(norm_out), d)?.0,
        )
        .map_err(|e| vb.defect(e))?;
        Ok(Self(block))
    }

    /// The block in place on `tokens` `[.., d]` (row-major).
    pub(crate) fn apply(&self, tokens: &mut [f32]) -> Result<()> {
        self.0.apply(tokens).map_err(at_run("a feed-forward block"))
    }

    /// The block on the tokens of `x` `[.., d]`, as new tokens.
    pub(crate) fn forward(&self, x: &[f32]) -> Result<Vec<f32>> {
        self.0.forward(x).map_err(at_run("a feed-forward block"))
    }
}

/// Linear layers with ReLU between them (`layers.{i}`).
#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    pub(crate) fn load(vb: &Scope, dims: &[usize]) -> Result<Self> {
        let vb = vb.pp("layers");
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::load(&vb.pp(i), w[0], w[1]))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// The layers on the rows of `x` `[.., d_in]`, ReLU after all but the last.
    pub(crate) fn forward(&self, x: &[f32]) -> Result<Vec<f32>> {
        let buffers = &mut MapBuffers::default();
        let mut y = x.to_vec();
        for (i, layer) in self.layers.iter().enumerate() {
            let relu = i + 1 < self.layers.len();
            y = layer.forward((&y, 1), None, relu, buffers)?;
        }
        Ok(y)
    }
}

/// A convolution without bias followed by an eval-mode BatchNorm, folded into one packed
/// convolution. A weight file whose convolution already has BatchNorm folded in (an ONNX export
/// with constant folding) holds the conv's folded `bias` and no BatchNorm: that is used as it is.
pub(crate) fn load_conv_bn(conv: &Scope, bn: &Scope, g: ConvGeometry) -> Result<PackedConv> {
    let pack = |scale: Option<&[f32]>, bias: &[f32]| -> Result<PackedConv> {
        conv.with_f32(&[g.cout, g.cin, g.kernel, g.kernel], "weight", |w| {
            PackedConv::new_scaled(g, w, scale, bias, conv.kernels())
        })?
        .map_err(|e| conv.defect(e))
    };
    if conv.has("bias") && !bn.has("weight") {
        let bias: Vec<f32> = conv.get(&[g.cout], "bias").to_vec1()?;
        return pack(None, &bias);
    }
    let vector = |name| -> Result<Vec<f32>> { Ok(bn.get(&[g.cout], name).to_vec1()?) };
    let (gamma, beta) = (vector("weight")?, vector("bias")?);
    let (mean, var) = (vector("running_mean")?, vector("running_var")?);
    let scale: Vec<f32> = (0..g.cout)
        .map(|co| gamma[co] / (var[co] + NORM_EPS as f32).sqrt())
        .collect();
    let bias: Vec<f32> = (0..g.cout)
        .map(|co| beta[co] - mean[co] * scale[co])
        .collect();
    pack(Some(&scale), &bias)
}

/// `nn.MultiheadAttention(d, M, batch_first=True)` without masks or dropout.
#[derive(Clone, Debug)]
pub(crate) struct MultiheadAttention {
    /// The query and key projections as one product (both read the same input).
    qk: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
    kernels: KernelPath,
}

impl MultiheadAttention {
    pub(crate) fn load(vb: &Scope, d: usize, heads: usize) -> Result<Self> {
        let w = vb.get(&[3 * d, d], "in_proj_weight");
        let b = vb.get(&[3 * d], "in_proj_bias");
        let rows = |first: usize, count: usize| -> Result<Linear> {
            Linear::from_parts(
                vb,
                &w.narrow(0, first * d, count * d)?,
                &b.narrow(0, first * d, count * d)?,
            )
        };
        Ok(Self {
            qk: rows(0, 2)?,
            v: rows(2, 1)?,
            out: Linear::load(&vb.pp("out_proj"), d, d)?,
            heads,
            kernels: vb.kernels(),
        })
    }

    /// `query_key` `[batch, len, d]` (queries and keys), `value` `[batch, len, d]`.
    pub(crate) fn forward(
        &self,
        query_key: &[f32],
        value: &[f32],
        batch: usize,
    ) -> Result<Vec<f32>> {
        let d = self.v.dims().0;
        let len = value.len() / (batch * d).max(1);
        let shape = AttentionShape {
            batch,
            len,
            heads: self.heads,
            head_dim: d / self.heads,
        };
        let buffers = &mut MapBuffers::default();
        let qk = self.qk.forward((query_key, batch), None, false, buffers)?;
        let v = self.v.forward((value, batch), None, false, buffers)?;
        let y = attention(&qk, &v, shape, self.kernels).map_err(at_run("self-attention"))?;
        self.out.forward((&y, batch), None, false, buffers)
    }
}
