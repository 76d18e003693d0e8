//! A convolution for the backbone: pre-packed weights with BatchNorm folded in, im2col and one
//! multi-threaded sgemm per sample, with bias, residual and ReLU fused into the output.
//!
//! candle's CPU `conv2d` copies the input to NHWC and re-flattens the kernel on every call and
//! runs single-threaded; this keeps NCHW throughout, packs the kernel once at load time and
//! hands the whole product to the `gemm` crate (AVX-512 kernels where the CPU has them).

use rayon::prelude::*;

/// Geometry of a square convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeometry {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel size (square).
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
}

impl ConvGeometry {
    /// Output `(rows, cols)` for an input of `(rows, cols)`.
    pub fn output(&self, rows: usize, cols: usize) -> (usize, usize) {
        let out = |n: usize| (n + 2 * self.padding - self.kernel) / self.stride + 1;
        (out(rows), out(cols))
    }
}

/// A convolution with its weights packed as a `[cout, cin*k*k]` row-major matrix and a bias.
#[derive(Clone, Debug)]
pub struct PackedConv {
    geometry: ConvGeometry,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// An NCHW feature map on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureMap {
    /// `[batch, channels, rows, cols]` row-major.
    pub data: Vec<f32>,
    /// Batch size.
    pub batch: usize,
    /// Channels.
    pub channels: usize,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
}

impl FeatureMap {
    fn plane(&self) -> usize {
        self.rows * self.cols
    }
}

impl PackedConv {
    /// Packs `weight` `[cout, cin, k, k]` (row-major) and `bias` `[cout]`; `None` when the lengths
    /// do not fit the geometry.
    pub fn new(geometry: ConvGeometry, weight: Vec<f32>, bias: Vec<f32>) -> Option<Self> {
        let g = geometry;
        let ok = weight.len() == g.cout * g.cin * g.kernel * g.kernel
            && bias.len() == g.cout
            && g.kernel > 0
            && g.stride > 0;
        ok.then_some(Self {
            geometry,
            weight,
            bias,
        })
    }

    /// The geometry.
    pub fn geometry(&self) -> ConvGeometry {
        self.geometry
    }

    /// `relu?(conv(x) + bias + residual?)`. `residual`, when given, has the output's shape.
    /// Returns `None` when `x` or `residual` do not fit.
    pub fn forward(
        &self,
        x: &FeatureMap,
        residual: Option<&FeatureMap>,
        relu: bool,
    ) -> Option<FeatureMap> {
        let g = self.geometry;
        if x.channels != g.cin || x.data.len() != x.batch * g.cin * x.plane() {
            return None;
        }
        if x.rows + 2 * g.padding < g.kernel || x.cols + 2 * g.padding < g.kernel {
            return None;
        }
        let (rows, cols) = g.output(x.rows, x.cols);
        let plane = rows * cols;
        let per_sample = g.cout * plane;
        if let Some(r) = residual {
            if r.data.len() != x.batch * per_sample
                || r.channels != g.cout
                || (r.rows, r.cols) != (rows, cols)
            {
                return None;
            }
        }
        let depth = g.cin * g.kernel * g.kernel;
        // One product for the whole batch: columns [depth, B*plane] (sample b in columns
        // b*plane..), product [cout, B*plane], then bias, residual and ReLU on the way to NCHW.
        let n = x.batch * plane;
        let mut columns = vec![0f32; depth * n];
        im2col(x, g, rows, cols, &mut columns);
        let mut product = vec![0f32; g.cout * n];
        sgemm(g.cout, n, depth, &self.weight, &columns, &mut product);
        let mut out = vec![0f32; x.batch * per_sample];
        out.par_chunks_mut(plane).enumerate().for_each(|(i, dst)| {
            let (b, c) = (i / g.cout, i % g.cout);
            let src = &product[c * n + b * plane..][..plane];
            let bias = self.bias[c];
            let floor = if relu { 0.0 } else { f32::NEG_INFINITY };
            match residual {
                Some(r) => {
                    let res = &r.data[i * plane..][..plane];
                    for ((d, &p), &r) in dst.iter_mut().zip(src).zip(res) {
                        *d = (p + bias + r).max(floor);
                    }
                }
                None => {
                    for (d, &p) in dst.iter_mut().zip(src) {
                        *d = (p + bias).max(floor);
                    }
                }
            }
        });
        Some(FeatureMap {
            data: out,
            batch: x.batch,
            channels: g.cout,
            rows,
            cols,
        })
    }
}

/// `dst [m, n] = lhs [m, k] · rhs [k, n]`, all row-major, on rayon's threads.
fn sgemm(m: usize, n: usize, k: usize, lhs: &[f32], rhs: &[f32], dst: &mut [f32]) {
    assert!(lhs.len() >= m * k && rhs.len() >= k * n && dst.len() >= m * n);
    let threads = rayon::current_num_threads();
    let parallelism = if threads > 1 && m * n * k > 32 * 1024 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above keep every access of the row-major strides in bounds, and
    // `dst` does not alias `lhs` or `rhs` (it is a distinct `&mut`).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// Unfolds `x` `[B, cin, rows, cols]` into `columns` `[cin*k*k, B*out_rows*out_cols]` with zero
/// padding; sample b fills columns `b*plane..(b+1)*plane`.
fn im2col(x: &FeatureMap, g: ConvGeometry, out_rows: usize, out_cols: usize, columns: &mut [f32]) {
    let k = g.kernel;
    let plane = out_rows * out_cols;
    let n = x.batch * plane;
    let (in_rows, in_cols) = (x.rows, x.cols);
    columns
        .par_chunks_mut(k * k * n)
        .enumerate()
        .for_each(|(c, block)| {
            for b in 0..x.batch {
                let src = &x.data[(b * g.cin + c) * in_rows * in_cols..][..in_rows * in_cols];
                for ky in 0..k {
                    for kx in 0..k {
                        let row_out = &mut block[(ky * k + kx) * n + b * plane..][..plane];
                        // Output columns whose input column is inside the map: [lo, hi).
                        let lo = g
                            .padding
                            .saturating_sub(kx)
                            .div_ceil(g.stride)
                            .min(out_cols);
                        let hi = (in_cols + g.padding)
                            .saturating_sub(kx)
                            .div_ceil(g.stride)
                            .clamp(lo, out_cols);
                        for oy in 0..out_rows {
                            let iy = (oy * g.stride + ky) as isize - g.padding as isize;
                            let dst = &mut row_out[oy * out_cols..][..out_cols];
                            if iy < 0 || iy as usize >= in_rows || lo == hi {
                                dst.fill(0.0);
                                continue;
                            }
                            let src_row = &src[iy as usize * in_cols..][..in_cols];
                            dst[..lo].fill(0.0);
                            dst[hi..].fill(0.0);
                            let first = lo * g.stride + kx - g.padding;
                            let inside = src_row[first..].iter().step_by(g.stride);
                            for (d, v) in dst[lo..hi].iter_mut().zip(inside) {
                                *d = *v;
                            }
                        }
                    }
                }
            }
        });
}

/// `MaxPool2d(3, stride 2, padding 1)` with -inf padding, as torchvision's ResNet stem.
pub fn max_pool_3x3_s2(x: &FeatureMap) -> FeatureMap {
    let out_rows = (x.rows + 2 - 3) / 2 + 1;
    let out_cols = (x.cols + 2 - 3) / 2 + 1;
    let mut data = vec![0f32; x.batch * x.channels * out_rows * out_cols];
    data.par_chunks_mut(out_rows * out_cols)
        .enumerate()
        .for_each(|(bc, dst)| {
            let src = &x.data[bc * x.plane()..][..x.plane()];
            for oy in 0..out_rows {
                for ox in 0..out_cols {
                    let mut m = f32::NEG_INFINITY;
                    for dy in 0..3 {
                        let iy = (oy * 2 + dy) as isize - 1;
                        if iy < 0 || iy as usize >= x.rows {
                            continue;
                        }
                        for dx in 0..3 {
                            let ix = (ox * 2 + dx) as isize - 1;
                            if ix >= 0 && (ix as usize) < x.cols {
                                m = m.max(src[iy as usize * x.cols + ix as usize]);
                            }
                        }
                    }
                    dst[oy * out_cols + ox] = m;
                }
            }
        });
    FeatureMap {
        data,
        batch: x.batch,
        channels: x.channels,
        rows: out_rows,
        cols: out_cols,
    }
}
