//! The AVX2+FMA tile: up to 6 pixels x 16 output channels, two 8-lane accumulators a pixel
//! (12 of the 16 registers; 2 hold the weights, 1 the broadcast input).

use std::arch::x86_64::*;

use super::{accumulate, by_pixels, each_pixel, Lanes, TileInput, TileOutput};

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
    // The epilogue's `each_pixel!` list covers every pixel of the tile.
    const { assert!(PIXELS <= 6) };
    // SAFETY: the caller has AVX2 and FMA and checked the reads.
    let acc = unsafe { accumulate::<Avx2, PIXELS, 2>(t) };
    // Bias, residual, an earlier panel's sum, ReLU (max(0, v) keeps NaN: vmaxps returns its
    // second operand when either is NaN), and a store of the block's real channels (masked
    // where a half has fewer than 8), pixel by pixel. A half with no real channel is skipped
    // whole: its address may lie past the output.
    let zero = _mm256_setzero_ps();
    let lanes = [out.lanes.min(8), out.lanes.saturating_sub(8).min(8)];
    let lane_index = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let masks = lanes.map(|l| _mm256_cmpgt_epi32(_mm256_set1_epi32(l as i32), lane_index));
    // SAFETY: `bias` holds the block's 16 floats.
    let bias: [__m256; 2] = std::array::from_fn(|half| {
        out.bias.map_or(zero, |b| unsafe {
            _mm256_loadu_ps(b.as_ptr().add(8 * half))
        })
    });
    // Pixel by pixel, unrolled (a loop would keep the accumulators on the stack).
    let write = |p: usize, a: &[__m256; 2]| {
        for half in 0..2 {
            if lanes[half] == 0 {
                continue;
            }
            let (at, mask) = (p * out.step + 8 * half, masks[half]);
            let mut v = _mm256_add_ps(a[half], bias[half]);
            if let Some(r) = out.residual {
                // SAFETY: the caller checked `(pixels - 1) * step + lanes <= r.len()`, and
                // the mask reads only this half's real lanes.
                v = _mm256_add_ps(v, unsafe { _mm256_maskload_ps(r.as_ptr().add(at), mask) });
            }
            if out.accumulate {
                // SAFETY: the caller vouches for `dst + p * step + lane`, lane < lanes, which
                // the mask reads.
                v = _mm256_add_ps(v, unsafe { _mm256_maskload_ps(out.dst.add(at), mask) });
            }
            if out.relu {
                v = _mm256_max_ps(zero, v);
            }
            // SAFETY: the caller vouches for `dst + p * step + lane`, lane < lanes (all 8 for
            // the unmasked store).
            unsafe {
                if lanes[half] == 8 {
                    _mm256_storeu_ps(out.dst.add(at), v);
                } else {
                    _mm256_maskstore_ps(out.dst.add(at), mask, v);
                }
            }
        }
    };
    each_pixel!(write, acc, [0, 1, 2, 3, 4, 5]);
}
