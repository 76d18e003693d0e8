//! The AVX2+FMA tile: up to 6 pixels x 16 output channels, two 8-lane accumulators a pixel
//! (12 of the 16 registers; 2 hold the weights, 1 the broadcast input).

use std::arch::x86_64::*;

use super::{accumulate, by_pixels, write_out, Lanes, MaskedLanes, TileInput, TileOutput};

/// AVX registers of 8 floats, with FMA.
struct Avx2;

impl Lanes for Avx2 {
    type V = __m256;
    const WIDTH: usize = 8;
    #[inline(always)]
    unsafe fn zero() -> __m256 {
        // SAFETY: the caller runs on AVX2.
        unsafe { _mm256_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        // SAFETY: the caller vouches for 8 aligned floats at `p`.
        unsafe { _mm256_load_ps(p) }
    }
    #[inline(always)]
    unsafe fn splat(p: *const f32) -> __m256 {
        // SAFETY: the caller vouches for `p`.
        unsafe { _mm256_broadcast_ss(&*p) }
    }
    #[inline(always)]
    unsafe fn fma(x: __m256, w: __m256, acc: __m256) -> __m256 {
        // SAFETY: the caller runs on FMA.
        unsafe { _mm256_fmadd_ps(x, w, acc) }
    }
    #[inline(always)]
    unsafe fn prefetch(p: *const f32) {
        // SAFETY: a hint that reads nothing; the caller keeps `p` in an allocation.
        unsafe { _mm_prefetch::<_MM_HINT_T1>(p.cast()) }
    }
}

/// The first `n` of 8 lanes: their count (a full register is stored unmasked: masked stores
/// are slow on AMD's cores) and the mask of `vmaskmovps`.
#[derive(Clone, Copy)]
struct Mask {
    lanes: usize,
    bits: __m256i,
}

impl MaskedLanes for Avx2 {
    type Mask = Mask;
    #[inline(always)]
    unsafe fn mask(n: usize) -> Mask {
        // SAFETY: the caller runs on AVX2.
        let bits = unsafe {
            let index = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), index)
        };
        Mask { lanes: n, bits }
    }
    #[inline(always)]
    unsafe fn add(a: __m256, b: __m256) -> __m256 {
        // SAFETY: the caller runs on AVX2.
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn relu(v: __m256) -> __m256 {
        // SAFETY: the caller runs on AVX2. vmaxps returns its second operand when either is
        // NaN.
        unsafe { _mm256_max_ps(_mm256_setzero_ps(), v) }
    }
    #[inline(always)]
    unsafe fn load_masked(p: *const f32, mask: Mask) -> __m256 {
        // SAFETY: the caller vouches for the lanes of `mask` at `p`, all the load reads.
        unsafe {
            if mask.lanes == 8 {
                _mm256_loadu_ps(p)
            } else {
                _mm256_maskload_ps(p, mask.bits)
            }
        }
    }
    #[inline(always)]
    unsafe fn store_masked(p: *mut f32, mask: Mask, v: __m256) {
        // SAFETY: the caller vouches for the lanes of `mask` at `p`, all the store writes.
        unsafe {
            if mask.lanes == 8 {
                _mm256_storeu_ps(p, v);
            } else {
                _mm256_maskstore_ps(p, mask.bits, v);
            }
        }
    }
}

/// # Safety
/// As [`super::TileFn`]: the CPU has AVX2 and FMA, `pixels` is 1 to 6 and every access is in
/// bounds.
pub(super) unsafe fn tile(pixels: usize, t: &TileInput, out: &TileOutput) {
    // SAFETY: forwarded from the caller.
    unsafe { by_pixels!(pixels, tile_n, t, out, [1, 2, 3, 4, 5, 6]) }
}

/// # Safety
/// As [`tile`].
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_n<const PIXELS: usize>(t: &TileInput, out: &TileOutput) {
    // SAFETY: the caller has AVX2 and FMA, checked the reads and vouches for the writes.
    unsafe { write_out::<Avx2, PIXELS, 2>(accumulate::<Avx2, PIXELS, 2>(t), out) }
}
