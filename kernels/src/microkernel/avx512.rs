//! The AVX-512 tile: up to 12 pixels x 32 output channels, two 16-lane accumulators a pixel.

use std::arch::x86_64::*;

use super::{accumulate, by_pixels, write_out, Lanes, MaskedLanes, TileInput, TileOutput};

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

impl MaskedLanes for Avx512 {
    type Mask = __mmask16;
    #[inline(always)]
    unsafe fn mask(n: usize) -> __mmask16 {
        ((1u32 << n) - 1) as u16
    }
    #[inline(always)]
    unsafe fn add(a: __m512, b: __m512) -> __m512 {
        // SAFETY: the caller runs on AVX-512F.
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn relu(v: __m512) -> __m512 {
        // SAFETY: the caller runs on AVX-512F. vmaxps returns its second operand when either
        // is NaN.
        unsafe { _mm512_max_ps(_mm512_setzero_ps(), v) }
    }
    #[inline(always)]
    unsafe fn load_masked(p: *const f32, mask: __mmask16) -> __m512 {
        // SAFETY: the caller vouches for the lanes of `mask` at `p`, all the load reads.
        unsafe { _mm512_maskz_loadu_ps(mask, p) }
    }
    #[inline(always)]
    unsafe fn store_masked(p: *mut f32, mask: __mmask16, v: __m512) {
        // SAFETY: the caller vouches for the lanes of `mask` at `p`, all the store writes.
        unsafe { _mm512_mask_storeu_ps(p, mask, v) }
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
    // SAFETY: the caller has AVX-512F, checked the reads and vouches for the writes.
    unsafe { write_out::<Avx512, PIXELS, 2>(accumulate::<Avx512, PIXELS, 2>(t), out) }
}
