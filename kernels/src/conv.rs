//! The backbone's convolution: NHWC activations with a zero border, weights packed once (with
//! BatchNorm folded in by the caller), a direct convolution with no im2col (or Winograd's
//! F(2x2, 3x3), [`ConvMethod`]), and bias, residual and ReLU fused into the write of the
//! output.
//!
//! candle's CPU `conv2d` copies the input to NHWC and re-flattens the kernel on every call. Here
//! the activations stay NHWC from the stem to the last level, each map carrying the zero border
//! its consumer's padding needs, so a convolution reads its input in place: for a tile of
//! output pixels and a block of output channels, the kernel path's [`ConvKernel`] sums every tap
//! and input channel in registers. The taps of one kernel row are neighbours in an NHWC row, so
//! a tile sees a row of taps as one tap of `k * cin` channels. A block's weights are read in
//! panels of at most 16 KiB (whole kernel rows, or part of one row's channels), each panel
//! going through all of a task's tiles while it sits in the L1 cache; a later panel adds to
//! what the earlier ones wrote. While the tiles go through one panel they hint the next into
//! the L2 cache, a share each: a layer whose weights outgrow the L2 cache (512 channels: 9 MiB)
//! would otherwise wait on the L3 cache at the start of every panel.

mod winograd;

use rayon::prelude::*;
use std::mem::MaybeUninit;

use crate::error::ShapeError;
use crate::isa::{KernelPath, Vectorized};
use crate::microkernel::{ConvKernel, Line, TileInput, TileOutput, LINE};
use winograd::Winograd;

/// Source values of each output channel that packing stages at a time: 64 bytes of every
/// channel's row (a cache line's worth; two lines where the row is not 64-byte aligned).
const PACK_SPAN: usize = 16;

/// Tiles that one parallel task computes (of one or more output rows).
const TILES_PER_TASK: usize = 8;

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
    /// Output `(rows, cols)` for an input of `(rows, cols)`; an error when the kernel does not
    /// fit the padded input.
    pub fn output(&self, rows: usize, cols: usize) -> Result<(usize, usize), ShapeError> {
        let out = |n: usize| {
            (n + 2 * self.padding)
                .checked_sub(self.kernel)
                .map(|d| d / self.stride + 1)
        };
        match (out(rows), out(cols)) {
            (Some(r), Some(c)) => Ok((r, c)),
            _ => Err(ShapeError::new(
                "conv",
                format!(
                    "an input that a {0}x{0} kernel with padding {1} fits",
                    self.kernel, self.padding
                ),
                format!("{rows}x{cols}"),
            )),
        }
    }
}

/// An NHWC feature map with a zero border: `[batch, rows + 2 pad, cols + 2 pad, channels]`,
/// owning its data (`Vec<f32>`) or borrowing it (`&[f32]`, see [`FeatureMap::from_nhwc`]).
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureMap<D = Vec<f32>> {
    data: D,
    batch: usize,
    rows: usize,
    cols: usize,
    channels: usize,
    pad: usize,
}

impl FeatureMap {
    /// A map of zeros.
    pub fn zeros(batch: usize, rows: usize, cols: usize, channels: usize, pad: usize) -> Self {
        Self {
            data: vec![0.0; padded_len([batch, rows, cols, channels], pad)],
            batch,
            rows,
            cols,
            channels,
            pad,
        }
    }

    /// Copies `data` `[batch, channels, rows, cols]` (NCHW, row-major) into a map with a border
    /// of `pad`; an error when the length does not match.
    pub fn from_nchw(data: &[f32], dims: [usize; 4], pad: usize) -> Result<Self, ShapeError> {
        Self::from_nchw_with(data, dims, pad, &mut MapBuffers::default())
    }

    /// [`FeatureMap::from_nchw`] into memory from `buffers` where one is large enough.
    pub fn from_nchw_with(
        data: &[f32],
        [batch, channels, rows, cols]: [usize; 4],
        pad: usize,
        buffers: &mut MapBuffers,
    ) -> Result<Self, ShapeError> {
        if data.len() != batch * channels * rows * cols {
            return Err(ShapeError::new(
                "feature map",
                format!(
                    "{} values for [{batch}, {channels}, {rows}, {cols}]",
                    batch * channels * rows * cols
                ),
                data.len(),
            ));
        }
        // Every interior value is written below.
        let mut map = Self::reusing(buffers, [batch, rows, cols, channels], pad);
        let row_stride = map.row_stride();
        if map.data.is_empty() {
            return Ok(map);
        }
        map.data
            .par_chunks_mut(row_stride)
            .enumerate()
            .for_each(|(i, dst)| {
                let (b, y) = (i / (rows + 2 * pad), i % (rows + 2 * pad));
                if y < pad || y >= rows + pad {
                    return;
                }
                for c in 0..channels {
                    let src = &data[((b * channels + c) * rows + y - pad) * cols..][..cols];
                    for (x, &v) in src.iter().enumerate() {
                        dst[(x + pad) * channels + c] = v;
                    }
                }
            });
        Ok(map)
    }

    /// A map in memory from `buffers` whose border is zero and whose interior holds whatever
    /// that memory held, for a kernel that writes every interior value.
    fn reusing(
        buffers: &mut MapBuffers,
        [batch, rows, cols, channels]: [usize; 4],
        pad: usize,
    ) -> Self {
        let len = padded_len([batch, rows, cols, channels], pad);
        let map = Self {
            data: buffers.take_floats(len),
            batch,
            rows,
            cols,
            channels,
            pad,
        };
        map.with_zero_border()
    }

    /// The map with its border set to zero.
    fn with_zero_border(mut self) -> Self {
        let (pad, c, rows, cols) = (self.pad, self.channels, self.rows, self.cols);
        if pad == 0 {
            return self;
        }
        let row_stride = self.row_stride();
        if row_stride == 0 {
            // No channels: no data.
            return self;
        }
        for (i, row) in self.data.chunks_mut(row_stride).enumerate() {
            let y = i % (rows + 2 * pad);
            if y < pad || y >= rows + pad {
                row.fill(0.0);
            } else {
                row[..pad * c].fill(0.0);
                row[(cols + pad) * c..].fill(0.0);
            }
        }
        self
    }

    /// The interior, `[batch, rows, cols, channels]` (NHWC): the data itself when there is no
    /// border.
    pub fn into_nhwc(self) -> Vec<f32> {
        if self.pad == 0 {
            self.data
        } else {
            self.to_nhwc()
        }
    }
}

impl<D: AsRef<[f32]>> FeatureMap<D> {
    /// Wraps `data` `[batch, rows, cols, channels]` (NHWC, row-major; owned or borrowed) as a
    /// map without a border; an error when the length does not match.
    pub fn from_nhwc(
        data: D,
        [batch, rows, cols, channels]: [usize; 4],
    ) -> Result<Self, ShapeError> {
        let want = batch * rows * cols * channels;
        if data.as_ref().len() != want {
            return Err(ShapeError::new(
                "feature map",
                format!("{want} values for [{batch}, {rows}, {cols}, {channels}]"),
                data.as_ref().len(),
            ));
        }
        Ok(Self {
            data,
            batch,
            rows,
            cols,
            channels,
            pad: 0,
        })
    }

    /// The map borrowing this one's data.
    pub fn view(&self) -> FeatureMap<&[f32]> {
        FeatureMap {
            data: self.data.as_ref(),
            batch: self.batch,
            rows: self.rows,
            cols: self.cols,
            channels: self.channels,
            pad: self.pad,
        }
    }

    /// The interior without the border, `[batch, rows, cols, channels]` (NHWC).
    pub fn to_nhwc(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.batch * self.rows * self.cols * self.channels);
        for b in 0..self.batch {
            for y in 0..self.rows {
                let start = self.at(b, y as isize, 0);
                out.extend_from_slice(&self.data.as_ref()[start..][..self.cols * self.channels]);
            }
        }
        out
    }

    /// Batch size.
    pub fn batch(&self) -> usize {
        self.batch
    }
    /// Rows of the interior.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Columns of the interior.
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// Channels.
    pub fn channels(&self) -> usize {
        self.channels
    }

    fn row_stride(&self) -> usize {
        (self.cols + 2 * self.pad) * self.channels
    }

    /// Offset of interior pixel `(y, x)` of sample `b`; `y` and `x` may reach `-pad`.
    fn at(&self, b: usize, y: isize, x: isize) -> usize {
        let padded_rows = self.rows + 2 * self.pad;
        let row = b * padded_rows + (y + self.pad as isize) as usize;
        row * self.row_stride() + (x + self.pad as isize) as usize * self.channels
    }
}

/// Floats of a `[batch, rows, cols, channels]` map with a border of `pad`.
fn padded_len([batch, rows, cols, channels]: [usize; 4], pad: usize) -> usize {
    batch * (rows + 2 * pad) * (cols + 2 * pad) * channels
}

/// The memory of maps a forward pass no longer needs, for its next maps (and, kept by the
/// caller, the next pass's): reused, a map needs no fresh pages faulted in (a 4 KiB page fault
/// costs microseconds, and the first touch of a fresh map doubled the stem's time) and no
/// zeroing of the interior that its convolution overwrites.
#[derive(Debug, Default)]
pub struct MapBuffers(Vec<Vec<f32>>);

impl MapBuffers {
    /// Keeps `map`'s memory for a later map.
    pub fn recycle(&mut self, map: FeatureMap) {
        self.keep(map.data);
    }

    /// Keeps `buffer`'s memory for a later map or buffer.
    pub fn keep(&mut self, buffer: Vec<f32>) {
        self.0.push(buffer);
    }

    /// `len` floats in the smallest kept buffer that holds them (else fresh zeros), their
    /// values whatever that memory held: for a caller that writes every one.
    pub fn take_floats(&mut self, len: usize) -> Vec<f32> {
        let fitting = (0..self.0.len())
            .filter(|&i| self.0[i].capacity() >= len)
            .min_by_key(|&i| self.0[i].capacity());
        let mut buffer = fitting.map_or_else(|| vec![0.0; len], |i| self.0.swap_remove(i));
        buffer.resize(len, 0.0);
        buffer
    }
}

/// How a convolution computes its sums.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvMethod {
    /// Every tap and input channel, the weights packed as they are.
    Direct,
    /// Winograd's F(2x2, 3x3), for 3x3 convolutions of stride 1 and padding 1: 2.25x fewer
    /// multiply-adds, the same result up to rounding for finite inputs (an infinite input can
    /// give NaN where the direct method gives an infinity).
    Winograd,
}

impl ConvMethod {
    /// Whether Winograd's method computes a convolution of geometry `g`.
    pub fn winograd_fits(g: ConvGeometry) -> bool {
        (g.kernel, g.stride, g.padding) == (3, 1, 1)
    }

    /// The faster method for `g`: Winograd's where it fits and its transformed weights (16
    /// points of `cin x cout`, 1.8x the direct method's) are at most 4 MiB. Measured on the
    /// backbone's shapes (Xeon, 2 threads, `cargo bench -p raptr-kernels`): 1.35-1.4x the
    /// direct method at 64 and 128 channels on AVX-512, 1.5-1.7x on AVX2, 1.33x at 256 channels
    /// on AVX-512 (hiber's backbone 46.7 -> 41.8 ms, median of 10 alternating runs); at 512
    /// channels (16 MiB, read once per pass from L3 for a 5x7 map) it is 1.8x slower. NEON and
    /// the portable path: unmeasured.
    pub fn fastest(g: ConvGeometry) -> Self {
        const MAX_WEIGHT_FLOATS: usize = (4 << 20) / 4;
        if Self::winograd_fits(g) && 16 * g.cin * g.cout <= MAX_WEIGHT_FLOATS {
            Self::Winograd
        } else {
            Self::Direct
        }
    }
}

/// A convolution with its weights packed for one kernel path: `[cout / block][k * k][cin]`
/// rows of `block` output channels (zero beyond `cout`), `block` being the path's
/// [`ConvKernel`] tile width, and a bias; or, computed by Winograd's method, its transformed
/// weights.
#[derive(Clone)]
pub struct PackedConv {
    geometry: ConvGeometry,
    kernel: ConvKernel,
    /// The direct method's packed weights (none for Winograd's).
    weight: Vec<Line>,
    bias: Vec<f32>,
    /// The panels a block's weights are read in ([`panels`] of the geometry and block).
    panels: Vec<Panel>,
    winograd: Option<Box<Winograd>>,
}

impl std::fmt::Debug for PackedConv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedConv({:?}, {:?})", self.geometry, self.kernel)
    }
}

/// The output buffer, written by several tasks at disjoint offsets.
struct SharedOutput(*mut f32);
// SAFETY: tasks write disjoint (pixel, channel block) ranges, see `PackedConv::forward`.
unsafe impl Sync for SharedOutput {}

impl SharedOutput {
    /// The address `at` floats into the buffer (no access).
    fn at(&self, at: usize) -> *mut f32 {
        self.0.wrapping_add(at)
    }
}

impl PackedConv {
    /// Packs `weight` `[cout, cin, k, k]` (row-major) and `bias` `[cout]` for the kernels of
    /// `path`, computed by [`ConvMethod::fastest`]; an error when the lengths do not fit the
    /// geometry.
    pub fn new(
        geometry: ConvGeometry,
        weight: &[f32],
        bias: &[f32],
        path: KernelPath,
    ) -> Result<Self, ShapeError> {
        Self::new_scaled(geometry, weight, None, bias, path)
    }

    /// [`PackedConv::new`] of `weight` with each output channel `co` multiplied by `scale[co]`
    /// as it is packed (a BatchNorm folded in without a scaled copy of the weights).
    pub fn new_scaled(
        geometry: ConvGeometry,
        weight: &[f32],
        scale: Option<&[f32]>,
        bias: &[f32],
        path: KernelPath,
    ) -> Result<Self, ShapeError> {
        Self::with_method(
            geometry,
            weight,
            scale,
            bias,
            path,
            ConvMethod::fastest(geometry),
        )
    }

    /// [`PackedConv::new_scaled`] computed by `method`; an error also when the method does
    /// not fit the geometry.
    pub fn with_method(
        geometry: ConvGeometry,
        weight: &[f32],
        scale: Option<&[f32]>,
        bias: &[f32],
        path: KernelPath,
        method: ConvMethod,
    ) -> Result<Self, ShapeError> {
        let g = geometry;
        let taps = g.kernel * g.kernel;
        let ok = weight.len() == g.cout * g.cin * taps
            && scale.is_none_or(|s| s.len() == g.cout)
            && bias.len() == g.cout
            && g.kernel > 0
            && g.stride > 0
            && g.cin > 0
            && g.cout > 0
            && (method == ConvMethod::Direct || ConvMethod::winograd_fits(g));
        if !ok {
            return Err(ShapeError::new(
                "conv weights",
                format!(
                    "{} weights, {} biases{} for {g:?} ({method:?})",
                    g.cout * g.cin * taps,
                    g.cout,
                    if scale.is_some() { " and scales" } else { "" }
                ),
                format!(
                    "{} weights, {} biases{}",
                    weight.len(),
                    bias.len(),
                    scale.map_or(String::new(), |s| format!(", {} scales", s.len()))
                ),
            ));
        }
        let kernel = ConvKernel::of(path);
        let block = kernel.block;
        let blocks = g.cout.div_ceil(block);
        let mut padded_bias = bias.to_vec();
        padded_bias.resize(blocks * block, 0.0);
        if method == ConvMethod::Winograd {
            return Ok(Self {
                geometry,
                kernel,
                weight: Vec::new(),
                bias: padded_bias,
                panels: Vec::new(),
                winograd: Some(Box::new(Winograd::new(g, weight, scale, path))),
            });
        }
        let lines = blocks * taps * g.cin * block / LINE;
        let mut packed: Vec<Line> = Vec::with_capacity(lines);
        // One block of output channels at a time, in spans of its source rows ([cin, k, k]
        // per channel): a span of every channel's row is read whole into a transposed stage
        // (in the L1 cache), which then gives each of the span's (tap, input channel) rows of
        // the block whole, its padding lanes as zeros. Every float is written once, by the
        // threads in parallel (zeroing the memory first would fault its pages in on one
        // thread).
        let row_len = taps * g.cin;
        uninit_floats(&mut packed.spare_capacity_mut()[..lines])
            .par_chunks_mut(row_len * block)
            .enumerate()
            .for_each(|(blk, rows)| {
                let first = blk * block;
                let lanes = block.min(g.cout - first);
                let src = &weight[first * row_len..][..lanes * row_len];
                let scale = scale.map(|s| &s[first..first + lanes]);
                let mut stage = vec![0.0f32; PACK_SPAN * block];
                for start in (0..row_len).step_by(PACK_SPAN) {
                    let span = PACK_SPAN.min(row_len - start);
                    for (lane, channel) in src.chunks_exact(row_len).enumerate() {
                        let factor = scale.map(|s| s[lane]);
                        for (i, &value) in channel[start..start + span].iter().enumerate() {
                            stage[i * block + lane] = factor.map_or(value, |f| value * f);
                        }
                    }
                    for (i, staged) in stage.chunks_exact(block).take(span).enumerate() {
                        let (ci, tap) = ((start + i) / taps, (start + i) % taps);
                        let row = &mut rows[(tap * g.cin + ci) * block..][..block];
                        let (used, padding) = row.split_at_mut(lanes);
                        used.iter_mut().zip(staged).for_each(|(w, &v)| {
                            w.write(v);
                        });
                        padding.iter_mut().for_each(|w| {
                            w.write(0.0);
                        });
                    }
                }
            });
        // SAFETY: the chunks above cover the `lines * LINE` floats of the capacity, and each
        // of their rows was written whole (used lanes and padding).
        unsafe { packed.set_len(lines) };
        Ok(Self {
            geometry,
            kernel,
            weight: packed,
            bias: padded_bias,
            panels: panels(g.kernel, g.kernel * g.cin, block),
            winograd: None,
        })
    }

    /// The 1x1 product `cin -> cout` without bias whose weights `weight` are packed for
    /// `kernel` as [`PackedConv::with_method`] packs them (Winograd's point products).
    fn product(cin: usize, cout: usize, kernel: ConvKernel, weight: Vec<Line>) -> Self {
        let block = kernel.block;
        Self {
            geometry: ConvGeometry {
                cin,
                cout,
                kernel: 1,
                stride: 1,
                padding: 0,
            },
            kernel,
            weight,
            bias: vec![0.0; cout.div_ceil(block) * block],
            panels: panels(1, cin, block),
            winograd: None,
        }
    }

    /// How the convolution computes its sums.
    pub fn method(&self) -> ConvMethod {
        match self.winograd {
            Some(_) => ConvMethod::Winograd,
            None => ConvMethod::Direct,
        }
    }

    /// The geometry.
    pub fn geometry(&self) -> ConvGeometry {
        self.geometry
    }

    /// The kernel the weights are packed for.
    pub fn kernel(&self) -> ConvKernel {
        self.kernel
    }

    /// The same convolution with a zero bias.
    pub fn without_bias(&self) -> Self {
        let bias = vec![0.0; self.bias.len()];
        Self {
            bias,
            ..self.clone()
        }
    }

    /// `relu?(conv(x) + bias + residual?)` as a map with a zero border of `out_pad`.
    /// `residual`, when given, has the output's shape (any border), or a batch of 1 that every
    /// sample adds. Returns an error when `x` (channels, or a border narrower than the padding)
    /// or `residual` do not fit.
    pub fn forward<X: AsRef<[f32]> + Sync>(
        &self,
        x: &FeatureMap<X>,
        residual: Option<FeatureMap<&[f32]>>,
        relu: bool,
        out_pad: usize,
    ) -> Result<FeatureMap, ShapeError> {
        self.forward_with(x, residual, relu, out_pad, &mut MapBuffers::default())
    }

    /// [`PackedConv::forward`] writing into memory from `buffers` where one is large enough.
    pub fn forward_with<X: AsRef<[f32]> + Sync>(
        &self,
        x: &FeatureMap<X>,
        residual: Option<FeatureMap<&[f32]>>,
        relu: bool,
        out_pad: usize,
        buffers: &mut MapBuffers,
    ) -> Result<FeatureMap, ShapeError> {
        let g = self.geometry;
        if x.channels != g.cin || x.pad < g.padding {
            return Err(ShapeError::new(
                "conv",
                format!("{} channels with a border of at least {}", g.cin, g.padding),
                format!("{} channels with a border of {}", x.channels, x.pad),
            ));
        }
        let (rows, cols) = g.output(x.rows, x.cols)?;
        if let Some(r) = &residual {
            let batch_fits = r.batch == x.batch || r.batch == 1;
            if !batch_fits || (r.rows, r.cols, r.channels) != (rows, cols, g.cout) {
                return Err(ShapeError::new(
                    "conv residual",
                    format!("[{} or 1, {rows}, {cols}, {}]", x.batch, g.cout),
                    format!("[{}, {}, {}, {}]", r.batch, r.rows, r.cols, r.channels),
                ));
            }
        }
        // The first panel of weights writes every interior value (TileOutput::accumulate off),
        // as does Winograd's method.
        let mut out = FeatureMap::reusing(buffers, [x.batch, rows, cols, g.cout], out_pad);
        if out.data.is_empty() {
            return Ok(out);
        }
        if let Some(winograd) = &self.winograd {
            winograd.forward(x, residual.as_ref(), &self.bias[..g.cout], relu, &mut out);
            return Ok(out);
        }
        // One tap per kernel row: its `k` taps' channels lie side by side in the input row.
        let taps: Vec<usize> = (0..g.kernel).map(|ky| ky * x.row_stride()).collect();
        let block = self.kernel.block;
        let tiles = row_tiles(cols, self.kernel.max_pixels);
        // The tiles of all output rows in a row, cut into tasks of TILES_PER_TASK: a small map
        // (a row of one tile) still gives each task several tiles to share its weight panels.
        let per_row = tiles.len();
        let all_tiles = x.batch * rows * per_row;
        let chunks = all_tiles.div_ceil(TILES_PER_TASK);
        let blocks = g.cout.div_ceil(block);
        let (shared, out_len) = (SharedOutput(out.data.as_mut_ptr()), out.data.len());
        let out_map = &out;
        let products = Products {
            input: x.data.as_ref(),
            step: g.stride * g.cin,
            taps: &taps,
            channels: g.kernel * g.cin,
            relu,
        };
        // Tasks in (block, tiles) order: each thread sweeps the map for one block of weights
        // at a time, which keeps those weights in its cache.
        (0..blocks * chunks).into_par_iter().for_each(|task| {
            let (blk, first) = (task / chunks, task % chunks * TILES_PER_TASK);
            let count = TILES_PER_TASK.min(all_tiles - first);
            let tile_at = |i: usize| {
                let (row, (ox, pixels)) = ((first + i) / per_row, tiles[(first + i) % per_row]);
                let (b, oy) = (row / rows, row % rows);
                let iy = (oy * g.stride) as isize - g.padding as isize;
                let ix = (ox * g.stride) as isize - g.padding as isize;
                let (y, x_out) = (oy as isize, ox as isize);
                let at = out_map.at(b, y, x_out) + blk * block;
                let residual = residual
                    .as_ref()
                    .map(|r| &r.data[r.at(b.min(r.batch - 1), y, x_out) + blk * block..]);
                TileAt {
                    base: x.at(b, iy, ix),
                    at,
                    pixels,
                    residual,
                }
            };
            // SAFETY: the tiles write this block's channels of this task's pixels, which no
            // other task touches; `block_tiles` checks that they lie inside the output.
            unsafe { self.block_tiles(&products, blk, count, tile_at, &shared, out_len) };
        });
        Ok(out)
    }

    /// Computes `count` tiles of output block `blk` (tile `i` as `tile_at(i)` places it) panel
    /// by panel: every tile runs through one panel of weights before the next panel, so the
    /// panel stays in the L1 cache; a later panel adds to what the earlier ones wrote, and the
    /// last applies the ReLU.
    ///
    /// Panics when a tile's output would leave the `out_len` floats at `dst`.
    ///
    /// # Safety
    /// The `out_len` floats at `dst` are writable and initialised, and nothing else reads or
    /// writes the tiles' outputs during the call.
    unsafe fn block_tiles<'r>(
        &self,
        products: &Products,
        blk: usize,
        count: usize,
        tile_at: impl Fn(usize) -> TileAt<'r>,
        dst: &SharedOutput,
        out_len: usize,
    ) {
        let g = self.geometry;
        let block = self.kernel.block;
        let lanes = block.min(g.cout - blk * block);
        let weights = as_floats(&self.weight);
        let block_weights = &weights[blk * products.taps.len() * products.channels * block..];
        for (i, panel) in self.panels.iter().enumerate() {
            let (first, last) = (i == 0, i + 1 == self.panels.len());
            let start = (panel.taps.start * products.channels + panel.channels.start) * block;
            let len = panel.taps.len() * panel.channels.len() * block;
            // The weights packed after this panel's (the next panel, or for the last the
            // next block's first, which a 1x1 product reads next on this thread and a
            // convolution's next task may), their rows shared out over the tiles to be
            // hinted into the cache. A tile hints one line a row at most: on AVX-512 (two
            // lines a row) a task of one tile hints half of the next panel.
            let ahead = &block_weights[start + len..];
            let ahead = &ahead[..len.min(ahead.len())];
            let ahead_per_tile = (ahead.len() / block).div_ceil(count.max(1)) * block;
            for (n, tile) in (0..count).map(&tile_at).enumerate() {
                let from = (n * ahead_per_tile).min(ahead.len());
                let input = TileInput {
                    input: products.input,
                    base: tile.base + panel.channels.start,
                    step: products.step,
                    taps: &products.taps[panel.taps.clone()],
                    channels: panel.channels.len(),
                    weights: &block_weights[start..][..len],
                    prefetch: &ahead[from..(from + ahead_per_tile).min(ahead.len())],
                };
                assert!(tile.at + (tile.pixels - 1) * g.cout + lanes <= out_len);
                let output = TileOutput {
                    dst: dst.at(tile.at),
                    step: g.cout,
                    lanes,
                    bias: first.then(|| &self.bias[blk * block..][..block]),
                    residual: if first { tile.residual } else { None },
                    accumulate: !first,
                    relu: last && products.relu,
                };
                // SAFETY: the output is inside the buffer (asserted above), initialised, and
                // only this call touches it (the caller vouches).
                unsafe { self.kernel.tile(tile.pixels, &input, &output) };
            }
        }
    }

    /// `relu?(x W^T + bias + residual?)` of a 1x1 convolution (a linear layer) on the rows of
    /// `x` `[rows, cin]`, written to `out` `[rows, cout]`, on this thread; `residual` has
    /// `out`'s shape. Returns an error when the convolution is not 1x1 with stride 1 and no
    /// padding, or a length does not fit.
    pub(crate) fn dense_rows(
        &self,
        x: &[f32],
        out: &mut [f32],
        residual: Option<&[f32]>,
        relu: bool,
    ) -> Result<(), ShapeError> {
        let g = self.geometry;
        let rows = x.len() / g.cin;
        let fits = g.kernel == 1
            && g.stride == 1
            && g.padding == 0
            && x.len() == rows * g.cin
            && out.len() == rows * g.cout
            && residual.is_none_or(|r| r.len() == out.len());
        if !fits {
            return Err(ShapeError::new(
                "linear rows",
                format!("1x1 rows of {} in, {} out", g.cin, g.cout),
                format!(
                    "{g:?}, {} in, {} out, residual {:?}",
                    x.len(),
                    out.len(),
                    residual.map(<[f32]>::len)
                ),
            ));
        }
        let tiles = row_tiles(rows, self.kernel.max_pixels);
        let products = Products {
            input: x,
            step: g.cin,
            taps: &[0],
            channels: g.cin,
            relu,
        };
        let block = self.kernel.block;
        let (shared, out_len) = (SharedOutput(out.as_mut_ptr()), out.len());
        for blk in 0..g.cout.div_ceil(block) {
            let tile_at = |i: usize| {
                let (first, pixels) = tiles[i];
                let at = first * g.cout + blk * block;
                TileAt {
                    base: first * g.cin,
                    at,
                    pixels,
                    residual: residual.map(|r| &r[at..]),
                }
            };
            // SAFETY: `out` is borrowed uniquely and initialised; `block_tiles` checks that
            // the tiles lie inside it.
            unsafe { self.block_tiles(&products, blk, tiles.len(), tile_at, &shared, out_len) };
        }
        Ok(())
    }
}

/// Packed weight floats in one panel: 16 KiB, a third of a current x86 core's L1 data cache.
const PANEL_FLOATS: usize = 4096;

/// What the tiles of one product read: the input, the step between its output pixels' inputs,
/// each tap's offset and channels (a kernel row's taps as one), and whether the output gets a
/// ReLU.
struct Products<'a> {
    input: &'a [f32],
    step: usize,
    taps: &'a [usize],
    channels: usize,
    relu: bool,
}

/// One tile of a task: where its input starts, where its output starts, its pixels, and the
/// residual from its first output.
struct TileAt<'r> {
    base: usize,
    at: usize,
    pixels: usize,
    residual: Option<&'r [f32]>,
}

/// A run of packed weight rows that a task's tiles go through together: whole kernel rows when
/// a row's channels (`k * cin`) fit a panel, else part of one row's channels.
#[derive(Clone)]
struct Panel {
    taps: std::ops::Range<usize>,
    channels: std::ops::Range<usize>,
}

/// The panels of `taps` taps of `cin` channels packed in rows of `block` floats, in packing
/// order, each at most [`PANEL_FLOATS`] (or one row).
fn panels(taps: usize, cin: usize, block: usize) -> Vec<Panel> {
    let rows = (PANEL_FLOATS / block).max(1);
    if taps == 1 {
        // A 1x1 product reads its weight rows once per tile either way: split, its tiles
        // would jump between their input rows (measured slower).
        vec![Panel {
            taps: 0..1,
            channels: 0..cin,
        }]
    } else if cin >= rows {
        // As few panels a tap as fit, of even size.
        let size = cin.div_ceil(cin.div_ceil(rows));
        (0..taps)
            .flat_map(|t| {
                (0..cin).step_by(size).map(move |c| Panel {
                    taps: t..t + 1,
                    channels: c..(c + size).min(cin),
                })
            })
            .collect()
    } else {
        let per_panel = rows / cin;
        (0..taps)
            .step_by(per_panel)
            .map(|t| Panel {
                taps: t..(t + per_panel).min(taps),
                channels: 0..cin,
            })
            .collect()
    }
}

/// The packed lines as floats.
fn as_floats(lines: &[Line]) -> &[f32] {
    // SAFETY: `Line` is `repr(C)` around `[f32; LINE]` with an alignment that is a multiple of
    // f32's and no padding (64 bytes of floats), so the lines are `LINE * len` floats in a row.
    unsafe { std::slice::from_raw_parts(lines.as_ptr().cast(), lines.len() * LINE) }
}

/// Lines not yet written, as floats not yet written.
fn uninit_floats(lines: &mut [MaybeUninit<Line>]) -> &mut [MaybeUninit<f32>] {
    // SAFETY: as `as_floats` (`MaybeUninit` has its type's layout), and the borrow is unique.
    unsafe { std::slice::from_raw_parts_mut(lines.as_mut_ptr().cast(), lines.len() * LINE) }
}

/// Splits a row of `cols` output pixels into `(first, pixels)` tiles of at most `max`, as even
/// as possible (50 columns, 12 at most: five tiles of 10, not four of 12 and one of 2).
fn row_tiles(cols: usize, max: usize) -> Vec<(usize, usize)> {
    let count = cols.div_ceil(max);
    let (size, longer) = (cols / count.max(1), cols % count.max(1));
    let mut first = 0;
    (0..count)
        .map(|i| {
            let pixels = size + usize::from(i < longer);
            first += pixels;
            (first - pixels, pixels)
        })
        .collect()
}

/// `MaxPool2d(3, stride 2, padding 1)` with -inf padding, as torchvision's ResNet stem, on the
/// kernels of `path`; the output has a zero border of `out_pad`, in memory from `buffers`
/// where one is large enough. NaN wins, as in PyTorch.
pub fn max_pool_3x3_s2(
    x: &FeatureMap,
    out_pad: usize,
    path: KernelPath,
    buffers: &mut MapBuffers,
) -> FeatureMap {
    let (out_rows, out_cols) = (x.rows.div_ceil(2), x.cols.div_ceil(2));
    // Every interior value is written below.
    let dims = [x.batch, out_rows, out_cols, x.channels];
    let mut out = FeatureMap::reusing(buffers, dims, out_pad);
    let (c, padded_rows) = (x.channels, out_rows + 2 * out_pad);
    let row_stride = out.row_stride();
    if out.data.is_empty() {
        return out;
    }
    out.data
        .par_chunks_mut(row_stride)
        .enumerate()
        .for_each(|(i, dst)| {
            let (b, y) = (i / padded_rows, i % padded_rows);
            if y < out_pad || y >= out_rows + out_pad {
                return;
            }
            path.vectorize(PoolRow {
                x,
                b,
                oy: y - out_pad,
                dst: &mut dst[out_pad * c..][..out_cols * c],
            })
        });
    out
}

/// One output row of [`max_pool_3x3_s2`] (its interior, `[cols, channels]`), as work for
/// [`KernelPath::vectorize`].
struct PoolRow<'a> {
    x: &'a FeatureMap,
    b: usize,
    oy: usize,
    dst: &'a mut [f32],
}

impl Vectorized for PoolRow<'_> {
    type Output = ();

    #[inline(always)]
    fn run<const FMA: bool>(self) {
        let (x, c, oy) = (self.x, self.x.channels, self.oy);
        for (ox, m) in self.dst.chunks_exact_mut(c).enumerate() {
            m.fill(f32::NEG_INFINITY);
            for iy in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(x.rows) {
                for ix in (2 * ox).saturating_sub(1)..(2 * ox + 2).min(x.cols) {
                    let src = &x.data[x.at(self.b, iy as isize, ix as isize)..][..c];
                    for (m, &v) in m.iter_mut().zip(src) {
                        // `v > m` is false for NaN: a NaN, once in, stays.
                        *m = if v > *m || v.is_nan() { v } else { *m };
                    }
                }
            }
        }
    }
}
