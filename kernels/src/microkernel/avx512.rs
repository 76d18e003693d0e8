//! The AVX-512 tile: up to 12 pixels x 32 output channels, two 16-lane accumulators a pixel.

use std::arch::x86_64::*;

use super::{accumulate, by_pixels, each_pixel, Lanes, TileInput, TileOutput};

/// AVX-512 registers of 16 floats.
struct Avx512;

impl Lanes for Avx512 {
    type V = __m512;
    const WIDTH: usize = 16;
    #[inline(always)]
    unsafe fn zero() -> __m512 {
        // SAFETY: the caller runs on AVX-512F.
        unsafe { _mm512_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        // SAFETY: the caller vouches for 16 aligned floats at `p`.
        unsafe { _mm512_load_ps(p) }
    }
    #[inline(always)]
    unsafe fn splat(p: *const f32) -> __m512 {
        // SAFETY: the caller vouches for `p`.
        unsafe { _mm512_set1_ps(*p) }
    }
    #[inline(always)]
    unsafe fn fma(x: __m512, w: __m512, acc: __m512) -> __m512 {
        // SAFETY: the caller runs on AVX-512F.
        unsafe { _mm512_fmadd_ps(x, w, acc) }
    }
    #[inline(always)]
    unsafe fn prefetch(p: *const f32) {
        // SAFETY: a hint that reads nothing; the caller keeps `p` in an allocation.
        unsafe { _mm_prefetch::<_MM_HINT_T1>(p.cast()) }
    }
}

/// # Safety
/// As [`super::TileFn`]: the CPU has AVX-512F, `pixels` is 1 to 12 and every access is in
/// bounds.
pub(super) unsafe fn tile(pixels: usize, t: &TileInput, out: &TileOutput) {
    // SAFETY: forwarded from the caller.
    unsafe {
        by_pixels!(
            pixels,
            tile_n,
            t,
            out,
            [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
        )
    }
}

/// # Safety
/// As [`tile`].
#[target_feature(enable = "avx512f")]
unsafe fn tile_n<const PIXELS: usize>(t: &TileInput, out: &TileOutput) {
    // The epilogue's `each_pixel!` list covers every pixel of the tile.
    const { assert!(PIXELS <= 12) };
    // SAFETY: the caller has AVX-512F and checked the reads.
    let acc = unsafe { accumulate::<Avx512, PIXELS, 2>(t) };
    // Bias, residual, an earlier panel's sum, ReLU (max(0, v) keeps NaN: vmaxps returns its
    // second operand when either is NaN), and a store masked to the block's real channels,
    // pixel by pixel (the accumulators stay in registers). A half with no real channel is
    // skipped whole: its address may lie past the output.
    let zero = _mm512_setzero_ps();
    let lanes = [out.lanes.min(16), out.lanes.saturating_sub(16).min(16)];
    // SAFETY: `bias` holds the block's 32 floats.
    let bias: [__m512; 2] = std::array::from_fn(|half| {
        out.bias.map_or(zero, |b| unsafe {
            _mm512_loadu_ps(b.as_ptr().add(16 * half))
        })
    });
    // Pixel by pixel, unrolled (a loop would keep the accumulators on the stack).
    let write = |p: usize, a: &[__m512; 2]| {
        for half in 0..2 {
            if lanes[half] == 0 {
                continue;
            }
            let mask = ((1u32 << lanes[half]) - 1) as u16;
            let at = p * out.step + 16 * half;
            let mut v = _mm512_add_ps(a[half], bias[half]);
            if let Some(r) = out.residual {
                // SAFETY: the caller checked `(pixels - 1) * step + lanes <= r.len()`, and
                // the mask reads only this half's real lanes.
                v = _mm512_add_ps(v, unsafe {
                    _mm512_maskz_loadu_ps(mask, r.as_ptr().add(at))
                });
            }
            if out.accumulate {
                // SAFETY: the caller vouches for `dst + p * step + lane`, lane < lanes, which
                // the mask reads.
                v = _mm512_add_ps(v, unsafe { _mm512_maskz_loadu_ps(mask, out.dst.add(at)) });
            }
            if out.relu {
                v = _mm512_max_ps(zero, v);
            }
            // SAFETY: the caller vouches for `dst + p * step + lane`, lane < lanes.
            unsafe { _mm512_mask_storeu_ps(out.dst.add(at), mask, v) };
        }
    };
    each_pixel!(write, acc, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]);
}
