//! The input projection: a 1x1 convolution and GroupNorm(32) per backbone level, to d
//! channels: a level `[B, D_s, L_s, C_s]` (channels last) -> its tokens `[B, D_s * L_s, d]`.
//! Implements weights/CONTRACT.md, section 3 ("Backbone and input projection"): the input
//! projection, `input_proj.{s}` = `Conv2d(C_s, d, 1)` then `GroupNorm(32, d)`, eps 1e-5.
//! Kernels: the 1x1 convolution is an `nn::Linear`, i.e. `raptr_kernels::conv::PackedConv`; the
//! GroupNorm is plain Rust here (`group_norm`, statistics in f64), no kernel.

use raptr_kernels::conv::MapBuffers;

use super::backbone::Level;
use super::nn::{Linear, NORM_EPS};
use crate::error::Result;
use crate::weights::Scope;

/// Groups of `nn.GroupNorm` in the input projections.
const GROUPS: usize = 32;

/// `nn.Conv2d(cin, d, 1)` then `nn.GroupNorm(32, d)`: the input projection of one level.
#[derive(Clone, Debug)]
pub(crate) struct InputProj {
    conv: Linear,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl InputProj {
    pub(crate) fn load(vb: &Scope, cin: usize, d: usize) -> Result<Self> {
        let (conv, norm) = (vb.pp(0), vb.pp(1));
        Ok(Self {
            conv: Linear::from_parts(
                &conv,
                &conv.get(&[d, cin, 1, 1], "weight").reshape((d, cin))?,
                &conv.get(&[d], "bias"),
            )?,
            gamma: norm.get(&[d], "weight").to_vec1()?,
            beta: norm.get(&[d], "bias").to_vec1()?,
        })
    }

    /// A level `[B, D_s, L_s, C_s]` (channels last) -> its tokens `[B, D_s * L_s, d]`
    /// (row-major).
    pub(crate) fn forward(&self, level: &Level) -> Result<Vec<f32>> {
        let [b, rows, cols, _] = level.dims;
        let buffers = &mut MapBuffers::default();
        let mut data = self.conv.forward((&level.data, b), None, false, buffers)?;
        let d = self.conv.dims().1;
        data.chunks_mut((rows * cols * d).max(1))
            .for_each(|sample| group_norm(sample, d, &self.gamma, &self.beta));
        Ok(data)
    }
}

/// GroupNorm of one sample's tokens `[n, d]` in place: each group of `d / 32` channels is
/// normalised over all tokens (statistics in f64), then scaled and shifted per channel.
fn group_norm(tokens: &mut [f32], d: usize, gamma: &[f32], beta: &[f32]) {
    let width = d / GROUPS;
    let count = (tokens.len() / d * width) as f64;
    for g in 0..GROUPS {
        let channels = g * width..(g + 1) * width;
        let group = || tokens.chunks(d).flat_map(|t| &t[channels.clone()]);
        let mean = group().map(|&v| v as f64).sum::<f64>() / count;
        let var = group().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / count;
        let inv = 1.0 / (var + NORM_EPS).sqrt();
        for token in tokens.chunks_mut(d) {
            for c in channels.clone() {
                let v = (token[c] as f64 - mean) * inv;
                token[c] = v as f32 * gamma[c] + beta[c];
            }
        }
    }
}
