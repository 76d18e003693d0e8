//! PyTorch's `nn.LayerNorm` over the last dimension of row-major rows, vectorised per kernel
//! path.

use rayon::prelude::*;

use crate::error::ShapeError;
use crate::isa::{mul_add, KernelPath, Vectorized};

/// Rows that one parallel task normalises.
const ROWS_PER_TASK: usize = 64;

/// Partial sums kept side by side, so that a sum over a row vectorises (a plain iterator sum
/// is one sequential chain of additions).
const SUM_LANES: usize = 16;

/// `nn.LayerNorm(d)`: `(x - mean) / sqrt(var + eps) * weight + bias` per row of `d` values,
/// with the biased variance, as PyTorch.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f32,
    path: KernelPath,
}

impl LayerNorm {
    /// A norm of `weight.len()` values; an error when `bias` has another length or there
    /// are none.
    pub fn new(
        weight: Vec<f32>,
        bias: Vec<f32>,
        eps: f32,
        path: KernelPath,
    ) -> Result<Self, ShapeError> {
        if weight.is_empty() || weight.len() != bias.len() {
            return Err(ShapeError::new(
                "layer norm",
                "as many biases as weights, at least one",
                format!("{} weights and {} biases", weight.len(), bias.len()),
            ));
        }
        Ok(Self {
            weight,
            bias,
            eps,
            path,
        })
    }

    /// Values per row.
    pub fn dim(&self) -> usize {
        self.weight.len()
    }

    /// Normalises each row of `rows` in place, on this thread; an error when the length is
    /// not a multiple of [`LayerNorm::dim`].
    pub fn apply(&self, rows: &mut [f32]) -> Result<(), ShapeError> {
        self.check(rows.len())?;
        self.path.vectorize(NormRows { norm: self, rows });
        Ok(())
    }

    /// The normalised rows of `x`, in parallel; an error as [`LayerNorm::apply`].
    pub fn forward(&self, x: &[f32]) -> Result<Vec<f32>, ShapeError> {
        self.check(x.len())?;
        let mut out = x.to_vec();
        out.par_chunks_mut(ROWS_PER_TASK * self.dim())
            .for_each(|rows| self.path.vectorize(NormRows { norm: self, rows }));
        Ok(out)
    }

    /// `Ok` when `len` values are whole rows.
    fn check(&self, len: usize) -> Result<(), ShapeError> {
        if len.is_multiple_of(self.dim()) {
            return Ok(());
        }
        Err(ShapeError::new(
            "layer norm",
            format!("rows of {} values", self.dim()),
            format!("{len} values"),
        ))
    }
}

/// Rows of a [`LayerNorm`], normalised in place, as work for [`KernelPath::vectorize`].
struct NormRows<'a> {
    norm: &'a LayerNorm,
    rows: &'a mut [f32],
}

impl Vectorized for NormRows<'_> {
    type Output = ();

    #[inline(always)]
    fn run<const FMA: bool>(self) {
        let LayerNorm {
            weight, bias, eps, ..
        } = self.norm;
        let d = weight.len();
        let inv_d = 1.0 / d as f32;
        for row in self.rows.chunks_exact_mut(d) {
            let mean = lane_sum(row, |x| x) * inv_d;
            let var = lane_sum(row, |x| (x - mean) * (x - mean)) * inv_d;
            let rstd = 1.0 / (var + eps).sqrt();
            for ((x, &w), &b) in row.iter_mut().zip(weight).zip(bias) {
                *x = mul_add::<FMA>((*x - mean) * rstd, w, b);
            }
        }
    }
}

/// `sum(f(x))` over `row`, in [`SUM_LANES`] partial sums.
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0.0f32; SUM_LANES];
    let chunks = row.chunks_exact(SUM_LANES);
    let tail: f32 = chunks.remainder().iter().map(|&x| f(x)).sum();
    for chunk in chunks {
        for (s, &x) in lanes.iter_mut().zip(chunk) {
            *s += f(x);
        }
    }
    lanes.iter().sum::<f32>() + tail
}
