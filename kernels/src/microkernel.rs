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

/// The accumulators of a tile: `[pixel][output channel in the block]`.
pub(crate) type Accumulators = [[f32; BLOCK]; MAX_TILE];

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

    /// Sums the products of a tile of `pixels` (1 to [`MAX_TILE`]) into `acc[..pixels]`.
    ///
    /// Panics when a read would leave `input` or `weights`.
    pub(crate) fn tile(self, pixels: usize, t: &TileInput, acc: &mut Accumulators) {
        assert!((1..=MAX_TILE).contains(&pixels));
        let last_tap = t.taps.iter().copied().max().unwrap_or(0);
        assert!(t.base + last_tap + (pixels - 1) * t.step + t.channels <= t.input.len());
        assert!(t.weights.len() >= t.taps.len() * t.channels);
        macro_rules! by_pixels {
            ($kernel:ident) => {
                match pixels {
                    1 => $kernel::<1>(t, acc),
                    2 => $kernel::<2>(t, acc),
                    3 => $kernel::<3>(t, acc),
                    4 => $kernel::<4>(t, acc),
                    5 => $kernel::<5>(t, acc),
                    6 => $kernel::<6>(t, acc),
                    7 => $kernel::<7>(t, acc),
                    8 => $kernel::<8>(t, acc),
                    9 => $kernel::<9>(t, acc),
                    10 => $kernel::<10>(t, acc),
                    11 => $kernel::<11>(t, acc),
                    _ => $kernel::<12>(t, acc),
                }
            };
        }
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx512` is only chosen where the CPU has AVX-512F (`best`, or a caller
            // that checked), and the asserts above keep every read in bounds.
            Self::Avx512 => unsafe { by_pixels!(tile_avx512) },
            _ => by_pixels!(tile_portable),
        }
    }
}

fn tile_portable<const PIXELS: usize>(t: &TileInput, out: &mut Accumulators) {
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
    out[..PIXELS].copy_from_slice(&acc);
}

/// # Safety
/// The CPU has AVX-512F and every read of `t` is in bounds (checked by [`Microkernel::tile`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512<const PIXELS: usize>(t: &TileInput, out: &mut Accumulators) {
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
    for (o, a) in out.iter_mut().zip(&acc) {
        _mm512_storeu_ps(o.as_mut_ptr(), a[0]);
        _mm512_storeu_ps(o.as_mut_ptr().add(16), a[1]);
    }
}
