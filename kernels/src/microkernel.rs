//! The inner loop of the convolution: a tile of up to [`MAX_TILE`] output pixels of one row by
//! [`BLOCK`] output channels, accumulated over every tap and input channel.
//!
//! The activations are NHWC, so the input of pixel `p` at tap `t`, channel `ci` sits at
//! `base + taps[t] + p * step + ci`: the kernel reads them in place (no im2col) and broadcasts
//! each against one packed row of [`BLOCK`] weights. The AVX-512 kernel keeps the
//! `tile x BLOCK` accumulators in 2 x tile registers; the portable one is the same loop in plain
//! Rust for CPUs without AVX-512.

/// Output channels one call computes (two AVX-512 registers).
pub const BLOCK: usize = 32;

/// Most output pixels one call computes (24 accumulators, 2 weight registers, 1 broadcast).
pub const MAX_TILE: usize = 12;

/// One input channel's weights for a block of output channels, aligned to a cache line.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(64))]
pub(crate) struct WeightRow(pub(crate) [f32; BLOCK]);

/// Which implementation of the kernels' inner loops runs (the convolution's tile, the
/// deformable sampling's rows).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Microkernel {
    /// `std::arch` AVX-512F fused multiply-adds (x86-64 CPUs that report `avx512f`).
    Avx512,
    /// Plain Rust, for any CPU.
    Portable,
}

/// Where a tile reads: `input[base + taps[t] + p * step + ci]` for pixel `p`, tap `t`, channel
/// `ci < channels`, against `weights[t * channels + ci]`.
pub(crate) struct TileInput<'a> {
    pub(crate) input: &'a [f32],
    pub(crate) base: usize,
    pub(crate) step: usize,
    pub(crate) taps: &'a [usize],
    pub(crate) channels: usize,
    pub(crate) weights: &'a [WeightRow],
}

/// Where a tile writes: `relu?(acc + bias + residual?)` for pixel `p`, channel `lane < lanes`
/// at `dst + p * step + lane`, the residual at `residual[p * step + lane]`.
pub(crate) struct TileOutput<'a> {
    pub(crate) dst: *mut f32,
    pub(crate) step: usize,
    pub(crate) lanes: usize,
    pub(crate) bias: &'a [f32; BLOCK],
    pub(crate) residual: Option<&'a [f32]>,
    pub(crate) relu: bool,
}

impl Microkernel {
    /// The fastest kernel this CPU runs.
    pub fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Self::Avx512;
        }
        Self::Portable
    }

    /// Whether this CPU runs the kernel.
    pub fn runs_here(self) -> bool {
        self == Self::Portable || self == Self::best()
    }

    /// Sums the products of a tile of `pixels` (1 to [`MAX_TILE`]) and writes them out.
    ///
    /// Panics when a read would leave `input`, `weights` or the residual.
    ///
    /// # Safety
    /// `out.dst + p * out.step + lane` for `p < pixels`, `lane < out.lanes` is writable, and
    /// nothing else reads or writes it during the call.
    pub(crate) unsafe fn tile(self, pixels: usize, t: &TileInput, out: &TileOutput) {
        assert!((1..=MAX_TILE).contains(&pixels) && out.lanes <= BLOCK);
        let last_tap = t.taps.iter().copied().max().unwrap_or(0);
        assert!(t.base + last_tap + (pixels - 1) * t.step + t.channels <= t.input.len());
        assert!(t.weights.len() >= t.taps.len() * t.channels);
        if let Some(r) = out.residual {
            assert!((pixels - 1) * out.step + out.lanes <= r.len());
        }
        macro_rules! by_pixels {
            ($kernel:ident) => {
                match pixels {
                    1 => $kernel::<1>(t, out),
                    2 => $kernel::<2>(t, out),
                    3 => $kernel::<3>(t, out),
                    4 => $kernel::<4>(t, out),
                    5 => $kernel::<5>(t, out),
                    6 => $kernel::<6>(t, out),
                    7 => $kernel::<7>(t, out),
                    8 => $kernel::<8>(t, out),
                    9 => $kernel::<9>(t, out),
                    10 => $kernel::<10>(t, out),
                    11 => $kernel::<11>(t, out),
                    _ => $kernel::<12>(t, out),
                }
            };
        }
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx512` is only chosen where the CPU has AVX-512F (`best`, or a caller
            // that checked), the asserts above keep every read in bounds, and the caller
            // vouches for the writes.
            Self::Avx512 => by_pixels!(tile_avx512),
            _ => by_pixels!(tile_portable),
        }
    }
}

/// # Safety
/// As [`Microkernel::tile`].
unsafe fn tile_portable<const PIXELS: usize>(t: &TileInput, out: &TileOutput) {
    let mut acc = [[0f32; BLOCK]; PIXELS];
    let mut rows = t.weights.iter();
    for &tap in t.taps {
        for ci in 0..t.channels {
            let w = &rows.next().expect("checked by the caller").0;
            for (p, acc) in acc.iter_mut().enumerate() {
                let x = t.input[t.base + tap + p * t.step + ci];
                for (a, &w) in acc.iter_mut().zip(w) {
                    *a += x * w;
                }
            }
        }
    }
    for (p, acc) in acc.iter().enumerate() {
        let dst = std::slice::from_raw_parts_mut(out.dst.add(p * out.step), out.lanes);
        let res = out.residual.map(|r| &r[p * out.step..][..out.lanes]);
        for (lane, d) in dst.iter_mut().enumerate() {
            let v = acc[lane] + out.bias[lane] + res.map_or(0.0, |r| r[lane]);
            *d = if out.relu && v < 0.0 { 0.0 } else { v };
        }
    }
}

/// # Safety
/// The CPU has AVX-512F, every read of `t` is in bounds (checked by [`Microkernel::tile`]) and
/// the writes are as [`Microkernel::tile`] requires.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512<const PIXELS: usize>(t: &TileInput, out: &TileOutput) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; PIXELS];
    let mut w = t.weights.as_ptr() as *const f32;
    let input = t.input.as_ptr().add(t.base);
    for &tap in t.taps {
        let x = input.add(tap);
        for ci in 0..t.channels {
            let w0 = _mm512_load_ps(w);
            let w1 = _mm512_load_ps(w.add(16));
            w = w.add(BLOCK);
            for (p, acc) in acc.iter_mut().enumerate() {
                let xp = _mm512_set1_ps(*x.add(p * t.step + ci));
                acc[0] = _mm512_fmadd_ps(xp, w0, acc[0]);
                acc[1] = _mm512_fmadd_ps(xp, w1, acc[1]);
            }
        }
    }
    // Bias, residual, ReLU (max(0, v) keeps NaN: vmaxps returns its second operand when
    // either is NaN), and a store masked to the block's real channels.
    let mask = (1u64 << out.lanes) - 1;
    let masks = [mask as u16, (mask >> 16) as u16];
    let bias = [
        _mm512_loadu_ps(out.bias.as_ptr()),
        _mm512_loadu_ps(out.bias.as_ptr().add(16)),
    ];
    let zero = _mm512_setzero_ps();
    for (p, a) in acc.iter().enumerate() {
        for half in 0..2 {
            let mut v = _mm512_add_ps(a[half], bias[half]);
            if let Some(r) = out.residual {
                let src = r.as_ptr().add(p * out.step + 16 * half);
                v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(masks[half], src));
            }
            if out.relu {
                v = _mm512_max_ps(zero, v);
            }
            _mm512_mask_storeu_ps(out.dst.add(p * out.step + 16 * half), masks[half], v);
        }
    }
}
