//! The inner loop of the convolution, one per instruction set: a tile of output pixels of one
//! row by a block of output channels, accumulated over every tap and input channel.
//!
//! The activations are NHWC, so the input of pixel `p` at tap `t`, channel `ci` sits at
//! `base + taps[t] + p * step + ci`: a kernel reads them in place (no im2col) and broadcasts
//! each against one packed row of `block` weights. Each instruction set brings its own tile
//! shape, described by its [`ConvKernel`]: the `pixels x block` accumulators fill most of its
//! registers, and the weights are packed in rows of its `block` (see `conv::PackedConv`).

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
mod portable;

use crate::isa::{Isa, KernelPath};

/// Sixteen floats on a cache line: the unit the packed weights are allocated in, so that every
/// packed row (a multiple of 16 floats) starts 64-byte aligned.
#[derive(Clone, Copy, PartialEq)]
#[repr(C, align(64))]
pub(crate) struct Line(pub(crate) [f32; LINE]);

/// Floats in a [`Line`].
pub(crate) const LINE: usize = 16;

/// Where a tile reads: `input[base + taps[t] + p * step + ci]` for pixel `p`, tap `t`, channel
/// `ci < channels`, against the packed row `weights[(t * channels + ci) * block..][..block]`.
pub(crate) struct TileInput<'a> {
    pub(crate) input: &'a [f32],
    pub(crate) base: usize,
    pub(crate) step: usize,
    pub(crate) taps: &'a [usize],
    pub(crate) channels: usize,
    /// Starts 64-byte aligned.
    pub(crate) weights: &'a [f32],
    /// Packed weights read after this tile's panel (by this task's tiles or another task's),
    /// hinted into the L2 cache a cache line beside each of this tile's first rows (one line
    /// a row at most), so that their reader does not wait on the L3 cache; may be empty.
    pub(crate) prefetch: &'a [f32],
}

/// Where a tile writes: `relu?(acc + bias + residual? + dst?)` for pixel `p`, channel
/// `lane < lanes` at `dst + p * step + lane`, the residual at `residual[p * step + lane]`;
/// with `accumulate`, what `dst` holds (the sum of an earlier panel of taps and channels) is
/// added.
pub(crate) struct TileOutput<'a> {
    pub(crate) dst: *mut f32,
    pub(crate) step: usize,
    pub(crate) lanes: usize,
    /// `block` floats, or none to add.
    pub(crate) bias: Option<&'a [f32]>,
    pub(crate) residual: Option<&'a [f32]>,
    pub(crate) accumulate: bool,
    pub(crate) relu: bool,
}

/// A tile function: `pixels` (1 to the kernel's `max_pixels`) output pixels.
///
/// # Safety
/// The instruction set of the kernel runs on this CPU, the reads of `t` and the residual are
/// in bounds, and the writes are as [`ConvKernel::tile`] requires.
type TileFn = unsafe fn(pixels: usize, t: &TileInput, out: &TileOutput);

/// One instruction set's convolution kernel: its tile shape and the function that computes a
/// tile. The weights it reads are packed in rows of `block` output channels.
#[derive(Clone, Copy)]
pub struct ConvKernel {
    /// Output channels of a tile (a multiple of 16 floats, the packing's row).
    pub block: usize,
    /// Most output pixels of a tile.
    pub max_pixels: usize,
    isa: Isa,
    tile: TileFn,
}

impl std::fmt::Debug for ConvKernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "ConvKernel({}: {} pixels x {} channels)",
            self.isa, self.max_pixels, self.block
        )
    }
}

impl ConvKernel {
    /// The convolution kernel of `path`.
    pub fn of(path: KernelPath) -> Self {
        let (block, max_pixels, tile): (usize, usize, TileFn) = match path.isa() {
            // 24 accumulators of 16 lanes, 2 weight registers and a broadcast of the 32.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => (32, 12, avx512::tile),
            // 12 accumulators of 8 lanes, 2 weight registers and a broadcast of the 16.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => (16, 6, avx2::tile),
            // 24 accumulators of 4 lanes, 4 weight registers and a broadcast of the 32.
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => (16, 6, neon::tile),
            _ => (16, 4, portable::tile),
        };
        Self {
            block,
            max_pixels,
            isa: path.isa(),
            tile,
        }
    }

    /// Sums the products of a tile of `pixels` (1 to `max_pixels`) and writes them out.
    ///
    /// Panics when a read would leave `input`, `weights`, `bias` or the residual.
    ///
    /// # Safety
    /// `out.dst + p * out.step + lane` for `p < pixels`, `lane < out.lanes` is writable (and
    /// initialised, with `out.accumulate`), and nothing else reads or writes it during the
    /// call.
    pub(crate) unsafe fn tile(&self, pixels: usize, t: &TileInput, out: &TileOutput) {
        assert!((1..=self.max_pixels).contains(&pixels) && (1..=self.block).contains(&out.lanes));
        let last_tap = t.taps.iter().copied().max().unwrap_or(0);
        assert!(t.base + last_tap + (pixels - 1) * t.step + t.channels <= t.input.len());
        assert!(t.weights.len() >= t.taps.len() * t.channels * self.block);
        assert!(t.weights.as_ptr().align_offset(64) == 0);
        assert!(out.bias.is_none_or(|b| b.len() >= self.block));
        if let Some(r) = out.residual {
            assert!((pixels - 1) * out.step + out.lanes <= r.len());
        }
        // SAFETY: a `ConvKernel` is only made from a `KernelPath`, which this CPU runs; the
        // asserts above keep every read in bounds, and the caller vouches for the writes.
        unsafe { (self.tile)(pixels, t, out) }
    }
}

/// The vector operations a tile's accumulation needs, on one instruction set's registers of
/// `WIDTH` floats. Implementations are `#[inline(always)]` wrappers of intrinsics, called only
/// from functions compiled for their instruction set.
pub(crate) trait Lanes {
    /// A register.
    type V: Copy;
    /// Floats in a register.
    const WIDTH: usize;
    /// # Safety
    /// The instruction set runs on this CPU.
    unsafe fn zero() -> Self::V;
    /// # Safety
    /// As [`Lanes::zero`], and `p..p + WIDTH` is readable and 64-byte aligned.
    unsafe fn load(p: *const f32) -> Self::V;
    /// # Safety
    /// As [`Lanes::zero`], and `p` is readable.
    unsafe fn splat(p: *const f32) -> Self::V;
    /// `x * w + acc`, fused.
    ///
    /// # Safety
    /// As [`Lanes::zero`].
    unsafe fn fma(x: Self::V, w: Self::V, acc: Self::V) -> Self::V;
    /// Hints the cache line at `p` into the L2 cache (nothing where the path has no hint).
    ///
    /// # Safety
    /// As [`Lanes::zero`], and `p` points into an allocation.
    #[inline(always)]
    unsafe fn prefetch(_p: *const f32) {}
}

/// The operations a tile's epilogue needs beyond [`Lanes`]: sums, the ReLU, and loads and
/// stores of the first `n` lanes of a register, which touch no memory past them (a block's
/// last register may have fewer real channels than lanes).
#[cfg(target_arch = "x86_64")]
pub(crate) trait MaskedLanes: Lanes {
    /// The first `n` lanes of a register, `n` from 1 to `WIDTH`.
    type Mask: Copy;
    /// # Safety
    /// As [`Lanes::zero`].
    unsafe fn mask(n: usize) -> Self::Mask;
    /// # Safety
    /// As [`Lanes::zero`].
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    /// `max(0, v)`, NaN kept (PyTorch's ReLU keeps NaN).
    ///
    /// # Safety
    /// As [`Lanes::zero`].
    unsafe fn relu(v: Self::V) -> Self::V;
    /// `p[lane]` for the lanes of `mask`, zero in the others.
    ///
    /// # Safety
    /// As [`Lanes::zero`], and the lanes of `mask` at `p` are readable (no alignment).
    unsafe fn load_masked(p: *const f32, mask: Self::Mask) -> Self::V;
    /// Writes the lanes of `mask` of `v` to `p`, and nothing else.
    ///
    /// # Safety
    /// As [`Lanes::zero`], and the lanes of `mask` at `p` are writable (no alignment).
    unsafe fn store_masked(p: *mut f32, mask: Self::Mask, v: Self::V);
}

/// The accumulators of a tile of `PIXELS` pixels by `REGS` registers of output channels: every
/// tap and input channel's broadcast input times its packed weight row, summed.
///
/// # Safety
/// The instruction set of `L` runs on this CPU, and the reads of `t` are in bounds (checked by
/// [`ConvKernel::tile`]: packed rows of `REGS * WIDTH` floats, one per tap and channel).
#[inline(always)]
pub(crate) unsafe fn accumulate<L: Lanes, const PIXELS: usize, const REGS: usize>(
    t: &TileInput,
) -> [[L::V; REGS]; PIXELS] {
    // SAFETY: forwarded from the caller; the hints stay inside `t.prefetch`.
    unsafe {
        let mut acc = [[L::zero(); REGS]; PIXELS];
        let mut w = t.weights.as_ptr();
        let input = t.input.as_ptr().add(t.base);
        // One hint a row, from the first (measured: a row's whole block at a time stalls on
        // the line fill buffers, and spreading the hints over every row costs the loop more).
        let mut ahead = t.prefetch.as_ptr();
        let mut ahead_lines = t.prefetch.len() / LINE;
        for &tap in t.taps {
            let x = input.add(tap);
            for ci in 0..t.channels {
                if ahead_lines > 0 {
                    L::prefetch(ahead);
                    ahead = ahead.add(LINE);
                    ahead_lines -= 1;
                }
                let mut row = [L::zero(); REGS];
                for (r, reg) in row.iter_mut().enumerate() {
                    *reg = L::load(w.add(r * L::WIDTH));
                }
                w = w.add(REGS * L::WIDTH);
                for (p, acc) in acc.iter_mut().enumerate() {
                    let xp = L::splat(x.add(p * t.step + ci));
                    for (a, &wr) in acc.iter_mut().zip(&row) {
                        *a = L::fma(xp, wr, *a);
                    }
                }
            }
        }
        acc
    }
}

/// Calls `$kernel::<N>($t, $out)` for `N = $pixels`, one of the listed tile widths.
macro_rules! by_pixels {
    ($pixels:expr, $kernel:ident, $t:expr, $out:expr, [$($n:literal),+]) => {
        match $pixels {
            $($n => $kernel::<$n>($t, $out),)+
            _ => unreachable!("a tile of {} pixels", $pixels),
        }
    };
}
pub(crate) use by_pixels;

/// Calls `$epilogue.write(p, &$acc[p])` for each pixel `p` of the listed ones that `$acc`
/// holds, one call after another (a tile's epilogue as straight code: looped, its
/// accumulators would be stored to the stack first).
#[cfg(target_arch = "x86_64")]
macro_rules! each_pixel {
    ($epilogue:ident, $acc:ident, [$($p:literal),+]) => {
        $(if let Some(a) = $acc.get($p) {
            $epilogue.write($p, a);
        })+
    };
}

/// Writes a tile's sums as [`TileOutput`] says, `relu?(acc + bias + residual? + dst?)`, pixel
/// by pixel with the accumulators in registers (unrolled by `each_pixel!`): the AVX-512 and
/// AVX2 tiles' epilogue (NEON has no masked loads and stores; its tile writes through a buffer).
///
/// # Safety
/// The instruction set of `L` runs on this CPU; `out.bias` holds `REGS * WIDTH` floats, and
/// the residual and `dst` (as [`ConvKernel::tile`] requires) are readable and writable at
/// `p * out.step + lane` for `p < PIXELS`, `lane < out.lanes`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn write_out<L: MaskedLanes, const PIXELS: usize, const REGS: usize>(
    acc: [[L::V; REGS]; PIXELS],
    out: &TileOutput,
) {
    // The `each_pixel!` list below covers every pixel of the tile.
    const { assert!(PIXELS <= 12) };
    // SAFETY: forwarded from the caller.
    unsafe {
        let epilogue = Epilogue::<L, REGS>::new(out);
        each_pixel!(epilogue, acc, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]);
    }
}

/// What every pixel of a tile's epilogue shares: its output, each register's real lanes
/// and mask, and the bias.
#[cfg(target_arch = "x86_64")]
struct Epilogue<'a, L: MaskedLanes, const REGS: usize> {
    out: &'a TileOutput<'a>,
    lanes: [usize; REGS],
    masks: [L::Mask; REGS],
    bias: [L::V; REGS],
}

#[cfg(target_arch = "x86_64")]
impl<'a, L: MaskedLanes, const REGS: usize> Epilogue<'a, L, REGS> {
    /// # Safety
    /// The instruction set of `L` runs on this CPU, and `out.bias` holds `REGS * WIDTH`
    /// floats.
    #[inline(always)]
    unsafe fn new(out: &'a TileOutput<'a>) -> Self {
        let lanes: [usize; REGS] =
            std::array::from_fn(|r| out.lanes.saturating_sub(r * L::WIDTH).min(L::WIDTH));
        // SAFETY: forwarded from the caller.
        unsafe {
            let full = L::mask(L::WIDTH);
            Self {
                out,
                lanes,
                masks: lanes.map(|n| L::mask(n.max(1))),
                bias: std::array::from_fn(|r| {
                    out.bias.map_or(L::zero(), |b| {
                        L::load_masked(b.as_ptr().add(r * L::WIDTH), full)
                    })
                }),
            }
        }
    }

    /// Writes pixel `p`'s registers `a`. A register with no real channel is skipped whole:
    /// its address may lie past the output.
    ///
    /// # Safety
    /// As [`write_out`], for pixel `p`.
    #[inline(always)]
    unsafe fn write(&self, p: usize, a: &[L::V; REGS]) {
        let out = self.out;
        for (r, &acc) in a.iter().enumerate() {
            if self.lanes[r] == 0 {
                continue;
            }
            let (at, mask) = (p * out.step + r * L::WIDTH, self.masks[r]);
            // SAFETY: the caller vouches for the lanes of `mask` at `at` in the residual and
            // the output.
            unsafe {
                let mut v = L::add(acc, self.bias[r]);
                if let Some(res) = out.residual {
                    v = L::add(v, L::load_masked(res.as_ptr().add(at), mask));
                }
                if out.accumulate {
                    v = L::add(v, L::load_masked(out.dst.add(at), mask));
                }
                if out.relu {
                    v = L::relu(v);
                }
                L::store_masked(out.dst.add(at), mask, v);
            }
        }
    }
}
