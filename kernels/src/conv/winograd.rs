//! Winograd's F(2x2, 3x3) for 3x3 convolutions of stride 1 and padding 1 (Lavin and Gray,
//! "Fast Algorithms for Convolutional Neural Networks", 2016).
//!
//! Each 2x2 block of outputs comes from the 4x4 block of inputs around it: the input block is
//! transformed (`B^T d B`), each of its 16 points is multiplied by that point's transformed
//! weights (`G g G^T`, `[cout, cin]`, made when the weights are packed), and the 16 products are
//! transformed back (`A^T m A`). That is 16 multiply-adds per input and output channel for 4
//! outputs instead of 36, in 16 dense products that the kernel path's tile computes at full
//! width whatever the map's size. The transforms add, subtract and (the weights') halve, so
//! for finite inputs the result differs from the direct convolution by rounding alone; an
//! infinite input becomes +inf at some transformed points and -inf at others, whose sum in the
//! output transform is NaN where the direct method gives an infinity. A NaN reaches exactly
//! the outputs whose 3x3 window holds it, as in the direct method.
//!
//! A task takes a group of blocks through the three steps with its data in a scratch buffer of
//! its thread.

use std::cell::RefCell;
use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::{uninit_floats, ConvGeometry, FeatureMap, PackedConv, SharedOutput};
use crate::isa::{KernelPath, Vectorized};
use crate::microkernel::{ConvKernel, Line, LINE};

/// Points of a transformed block (4 x 4).
const POINTS: usize = 16;

/// Most blocks a task takes through the transforms and products: four of the widest tile's
/// rows of pixels (48 on AVX-512); at 128 channels their transformed inputs and products
/// (16 points each, 768 KiB) and the transformed weights (1 MiB) share a core's 2 MiB L2 (at
/// 256 channels the weights, 4 MiB, come from L3).
const TILES_PER_GROUP: usize = 4;

thread_local! {
    /// Each thread's scratch: a group's transformed inputs, products and partial sums.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// A 3x3 convolution of stride 1 and padding 1 as F(2x2, 3x3): the product of each point of
/// the transformed blocks, `cin -> cout` without bias.
#[derive(Clone, Debug)]
pub(super) struct Winograd {
    points: Vec<PackedConv>,
    /// The path the transforms are compiled for.
    path: KernelPath,
}

impl Winograd {
    /// The transformed weights of `weight` `[cout, cin, 3, 3]` (row-major), each output
    /// channel `co` multiplied by `scale[co]`, packed for `path`.
    pub(super) fn new(
        g: ConvGeometry,
        weight: &[f32],
        scale: Option<&[f32]>,
        path: KernelPath,
    ) -> Self {
        let (cin, cout) = (g.cin, g.cout);
        let kernel = ConvKernel::of(path);
        let block = kernel.block;
        let blocks = cout.div_ceil(block);
        let lines = blocks * cin * block / LINE;
        // Each point's `[cout, cin]` product packed as the direct method packs a 1x1
        // convolution, written straight from `G w G^T` of every kernel: a task per block of
        // output channels transforms each of its kernels once and writes the 16 points into
        // the 16 products' rows of that block (`rows[block][point]`), padding lanes as zeros.
        let mut packed: Vec<Vec<Line>> = (0..POINTS).map(|_| Vec::with_capacity(lines)).collect();
        let mut rows: Vec<Vec<&mut [MaybeUninit<f32>]>> =
            (0..blocks).map(|_| Vec::with_capacity(POINTS)).collect();
        for point in &mut packed {
            let chunks = uninit_floats(&mut point.spare_capacity_mut()[..lines])
                .chunks_exact_mut(cin * block);
            rows.iter_mut().zip(chunks).for_each(|(r, c)| r.push(c));
        }
        rows.into_par_iter()
            .enumerate()
            .for_each(|(blk, mut points)| {
                let first = blk * block;
                for lane in 0..block {
                    let co = first + lane;
                    for ci in 0..cin {
                        let values = if co < cout {
                            let s = scale.map_or(1.0, |s| s[co]);
                            transform_weights(&weight[(co * cin + ci) * 9..][..9], s)
                        } else {
                            [0.0; POINTS]
                        };
                        for (point, v) in points.iter_mut().zip(values) {
                            point[ci * block + lane].write(v);
                        }
                    }
                }
            });
        let points = packed
            .into_iter()
            .map(|mut weight| {
                // SAFETY: the tasks above wrote every lane of every input channel of every
                // block of this point's `lines * LINE` floats.
                unsafe { weight.set_len(lines) };
                PackedConv::product(cin, cout, kernel, weight)
            })
            .collect();
        Self { points, path }
    }

    /// `relu?(conv(x) + bias + residual?)` into `out` (its interior, every value written):
    /// the checks of [`PackedConv::forward_with`] passed, `x`'s border is at least 1.
    pub(super) fn forward<X: AsRef<[f32]> + Sync>(
        &self,
        x: &FeatureMap<X>,
        residual: Option<&FeatureMap<&[f32]>>,
        bias: &[f32],
        relu: bool,
        out: &mut FeatureMap,
    ) {
        let (rows, cols) = (x.rows, x.cols);
        let (block_rows, block_cols) = (rows.div_ceil(2), cols.div_ceil(2));
        let blocks = x.batch * block_rows * block_cols;
        // Groups of whole tiles, at most TILES_PER_GROUP of them, and a task for every thread
        // when the blocks are few (a small map); no smaller, since each group reads every
        // point's weights.
        let tile = self.points[0].kernel().max_pixels;
        let per_task = blocks.div_ceil(rayon::current_num_threads());
        let group = per_task.div_ceil(tile).clamp(1, TILES_PER_GROUP) * tile;
        let shared = SharedOutput(out.data.as_mut_ptr());
        let out_map = &*out;
        (0..blocks.div_ceil(group))
            .into_par_iter()
            .for_each(|task| {
                let first = task * group;
                let count = group.min(blocks - first);
                let place = |i: usize| {
                    let block = first + i;
                    let (b, by, bx) = (
                        block / (block_rows * block_cols),
                        block / block_cols % block_rows,
                        block % block_cols,
                    );
                    (b, 2 * by, 2 * bx)
                };
                let group = Group {
                    x,
                    count,
                    place: &place,
                };
                SCRATCH.with_borrow_mut(|scratch| {
                    let (cin, cout) = (x.channels, out_map.channels);
                    let (v_len, m_len) = (POINTS * count * cin, POINTS * count * cout);
                    scratch.resize(v_len + m_len + POINTS * cin.max(cout) + cin, 0.0);
                    let (v, rest) = scratch.split_at_mut(v_len);
                    let (m, rest) = rest.split_at_mut(m_len);
                    let (partial, zeros) = rest.split_at_mut(POINTS * cin.max(cout));
                    zeros.fill(0.0);
                    self.path.vectorize(TransformInputs {
                        group: &group,
                        zeros,
                        partial: &mut partial[..POINTS * cin],
                        v,
                    });
                    for (point, product) in self.points.iter().enumerate() {
                        product
                            .dense_rows(
                                &v[point * count * cin..][..count * cin],
                                &mut m[point * count * cout..][..count * cout],
                                None,
                                false,
                            )
                            .expect("a 1x1 product of the group's rows");
                    }
                    self.path.vectorize(TransformOutputs {
                        group: &group,
                        m,
                        sums: partial,
                        residual,
                        bias,
                        relu,
                        out: out_map,
                        dst: &shared,
                    });
                });
            });
    }
}

/// `G w G^T` of one 3x3 kernel `w` (row-major) times `scale`, as 16 points row-major, with
/// `G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]]`.
fn transform_weights(w: &[f32], scale: f32) -> [f32; POINTS] {
    let g = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    // Down the columns, then along the rows.
    let cols: [[f32; 4]; 3] = std::array::from_fn(|j| g(w[j], w[3 + j], w[6 + j]));
    let mut out = [0f32; POINTS];
    for a in 0..4 {
        let row = g(cols[0][a], cols[1][a], cols[2][a]);
        for (b, &v) in row.iter().enumerate() {
            out[4 * a + b] = v * scale;
        }
    }
    out
}

/// A task's blocks: `place(i)` is block `i`'s sample and first output row and column.
struct Group<'a, X, P> {
    x: &'a FeatureMap<X>,
    count: usize,
    place: &'a P,
}

impl<X: AsRef<[f32]>, P: Fn(usize) -> (usize, usize, usize)> Group<'_, X, P> {
    /// `B^T d B` of block `i`'s 4x4 inputs into `v[point][i][..]`, with
    /// `B^T = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]`; an input past the
    /// map's border reads `zeros`. `partial` holds the 16 channel rows between the passes.
    #[inline(always)]
    fn transform_input(&self, i: usize, zeros: &[f32], partial: &mut [f32], v: &mut [f32]) {
        let x = self.x;
        let (c, data) = (x.channels, x.data.as_ref());
        let (b, y0, x0) = (self.place)(i);
        // The block's inputs start one pixel up and left of its outputs; the border (at least
        // one pixel) holds the padding, and rows or columns past it read zeros.
        let input = |r: usize, col: usize| -> &[f32] {
            let (iy, ix) = (y0 + r, x0 + col);
            if iy > x.rows + x.pad || ix > x.cols + x.pad {
                zeros
            } else {
                let at = x.at(b, iy as isize - 1, ix as isize - 1);
                &data[at..at + c]
            }
        };
        // Down each column (`t[col][r]` in `partial`), then along each row into the points.
        for col in 0..4 {
            let d = [input(0, col), input(1, col), input(2, col), input(3, col)];
            combine(four_mut(partial, 4 * col * c, c, c), d);
        }
        let n = self.count;
        for r in 0..4 {
            let t = |col: usize| &partial[(4 * col + r) * c..][..c];
            let t = [t(0), t(1), t(2), t(3)];
            combine(four_mut(v, (4 * r * n + i) * c, n * c, c), t);
        }
    }

    /// `A^T m A` of each block's products (`m` `[point][block][cout]`) plus `bias` and the
    /// residual, with the ReLU, written to the block's outputs inside the map, with
    /// `A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]`; `sums` (8 channel rows) holds the partial sums.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn write_out(
        &self,
        m: &[f32],
        sums: &mut [f32],
        residual: Option<&FeatureMap<&[f32]>>,
        bias: &[f32],
        relu: bool,
        out: &FeatureMap,
        dst: &SharedOutput,
    ) {
        let (n, c) = (self.count, out.channels);
        // The zipped passes below stop at the shortest row.
        assert_eq!(bias.len(), c, "a bias for every output channel");
        for i in 0..n {
            let (b, y0, x0) = (self.place)(i);
            let point = |p: usize| &m[(p * n + i) * c..][..c];
            // Along each row of points (`s[r][k]`), then down the rows into the outputs.
            for r in 0..4 {
                let (s0, s1) = sums[r * 2 * c..][..2 * c].split_at_mut(c);
                let (m0, m1, m2, m3) = (
                    point(4 * r),
                    point(4 * r + 1),
                    point(4 * r + 2),
                    point(4 * r + 3),
                );
                for (((s0, s1), (&a, &b)), (&p, &q)) in s0
                    .iter_mut()
                    .zip(s1)
                    .zip(m0.iter().zip(m1))
                    .zip(m2.iter().zip(m3))
                {
                    *s0 = a + b + p;
                    *s1 = b - p - q;
                }
            }
            for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let (oy, ox) = (y0 + dy, x0 + dx);
                if oy >= out.rows || ox >= out.cols {
                    continue;
                }
                let s = |r: usize| &sums[(r * 2 + dx) * c..][..c];
                let (s0, s1, s2, s3) = (s(0), s(1), s(2), s(3));
                let at = out.at(b, oy as isize, ox as isize);
                let res = residual.map(|r| {
                    let at = r.at(b.min(r.batch - 1), oy as isize, ox as isize);
                    &r.data[at..at + c]
                });
                assert!(at + c <= out.data.len());
                // SAFETY: `at..at + c` is inside the output (asserted), and only this task
                // writes this block's pixels.
                let o = unsafe { std::slice::from_raw_parts_mut(dst.at(at), c) };
                // Branch-free passes over the channels (zipped slices: no bounds checks), so
                // that each vectorises.
                let rows = o.iter_mut().zip(s0.iter().zip(s1)).zip(s2.iter().zip(s3));
                if dy == 0 {
                    rows.for_each(|((o, (&a, &b)), (&e, _))| *o = a + b + e);
                } else {
                    rows.for_each(|((o, (_, &b)), (&e, &f))| *o = b - e - f);
                }
                // `v < 0` is false for NaN: NaN stays NaN, as PyTorch's ReLU keeps it.
                let store = |o: &mut f32, v: f32| *o = if relu && v < 0.0 { 0.0 } else { v };
                match res {
                    Some(res) => o
                        .iter_mut()
                        .zip(bias.iter().zip(res))
                        .for_each(|(o, (&b, &r))| store(o, *o + b + r)),
                    None => o.iter_mut().zip(bias).for_each(|(o, &b)| store(o, *o + b)),
                }
            }
        }
    }
}

/// `out = B^T d` along one axis of a block, channel by channel: `d0 - d2`, `d1 + d2`,
/// `d2 - d1`, `d1 - d3`.
#[inline(always)]
fn combine([o0, o1, o2, o3]: [&mut [f32]; 4], [d0, d1, d2, d3]: [&[f32]; 4]) {
    let c = o0.len();
    let lens = [
        o1.len(),
        o2.len(),
        o3.len(),
        d0.len(),
        d1.len(),
        d2.len(),
        d3.len(),
    ];
    assert!(lens.iter().all(|&l| l == c));
    for j in 0..c {
        let (a, b, e, f) = (d0[j], d1[j], d2[j], d3[j]);
        o0[j] = a - e;
        o1[j] = b + e;
        o2[j] = e - b;
        o3[j] = b - f;
    }
}

/// The input transform of a group's blocks, as work for [`KernelPath::vectorize`].
struct TransformInputs<'a, X, P> {
    group: &'a Group<'a, X, P>,
    zeros: &'a [f32],
    partial: &'a mut [f32],
    v: &'a mut [f32],
}

impl<X: AsRef<[f32]>, P: Fn(usize) -> (usize, usize, usize)> Vectorized
    for TransformInputs<'_, X, P>
{
    type Output = ();

    #[inline(always)]
    fn run<const FMA: bool>(self) {
        for i in 0..self.group.count {
            self.group
                .transform_input(i, self.zeros, self.partial, self.v);
        }
    }
}

/// The output transform of a group's blocks, as work for [`KernelPath::vectorize`].
struct TransformOutputs<'a, X, P> {
    group: &'a Group<'a, X, P>,
    m: &'a [f32],
    sums: &'a mut [f32],
    residual: Option<&'a FeatureMap<&'a [f32]>>,
    bias: &'a [f32],
    relu: bool,
    out: &'a FeatureMap,
    dst: &'a SharedOutput,
}

impl<X: AsRef<[f32]>, P: Fn(usize) -> (usize, usize, usize)> Vectorized
    for TransformOutputs<'_, X, P>
{
    type Output = ();

    #[inline(always)]
    fn run<const FMA: bool>(self) {
        self.group.write_out(
            self.m,
            self.sums,
            self.residual,
            self.bias,
            self.relu,
            self.out,
            self.dst,
        );
    }
}

/// The four slices of `len` floats at `start`, `start + stride`, ... of `s` (`stride >= len`).
#[inline(always)]
fn four_mut(s: &mut [f32], start: usize, stride: usize, len: usize) -> [&mut [f32]; 4] {
    let (a, s) = s[start..].split_at_mut(stride);
    let (b, s) = s.split_at_mut(stride);
    let (c, d) = s.split_at_mut(stride);
    [&mut a[..len], &mut b[..len], &mut c[..len], &mut d[..len]]
}
