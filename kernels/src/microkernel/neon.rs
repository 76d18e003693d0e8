//! The NEON tile: up to 6 pixels x 16 output channels, four 4-lane accumulators a pixel
//! (24 of the 32 registers; 4 hold the weights, 1 the broadcast input).

use std::arch::aarch64::*;

use super::{accumulate, by_pixels, Lanes, TileInput, TileOutput};

/// Output channels of the tile.
const BLOCK: usize = 16;

/// NEON registers of 4 floats.
struct Neon;

impl Lanes for Neon {
    type V = float32x4_t;
    const WIDTH: usize = 4;
    #[inline(always)]
    unsafe fn zero() -> float32x4_t {
        // SAFETY: the caller runs on NEON.
        unsafe { vdupq_n_f32(0.0) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> float32x4_t {
        // SAFETY: the caller vouches for 4 floats at `p`.
        unsafe { vld1q_f32(p) }
    }
    #[inline(always)]
    unsafe fn splat(p: *const f32) -> float32x4_t {
        // SAFETY: the caller vouches for `p`.
        unsafe { vld1q_dup_f32(p) }
    }
    #[inline(always)]
    unsafe fn fma(x: float32x4_t, w: float32x4_t, acc: float32x4_t) -> float32x4_t {
        // SAFETY: the caller runs on NEON.
        unsafe { vfmaq_f32(acc, x, w) }
    }
}

/// # Safety
/// As [`super::TileFn`]: the CPU has NEON, `pixels` is 1 to 6 and every access is in bounds.
pub(super) unsafe fn tile(pixels: usize, t: &TileInput, out: &TileOutput) {
    // SAFETY: forwarded from the caller.
    unsafe { by_pixels!(pixels, tile_n, t, out, [1, 2, 3, 4, 5, 6]) }
}

/// # Safety
/// As [`tile`].
#[target_feature(enable = "neon")]
unsafe fn tile_n<const PIXELS: usize>(t: &TileInput, out: &TileOutput) {
    // SAFETY: the caller has NEON and checked the reads.
    let acc = unsafe { accumulate::<Neon, PIXELS, 4>(t) };
    // Bias, residual, an earlier panel's sum, ReLU (vmaxq_f32 returns NaN when either operand
    // is NaN, as PyTorch's ReLU keeps NaN), then the block's real channels are written.
    let zero = vdupq_n_f32(0.0);
    // SAFETY: `bias` holds BLOCK floats.
    let bias: [float32x4_t; 4] = std::array::from_fn(|q| {
        out.bias
            .map_or(zero, |b| unsafe { vld1q_f32(b.as_ptr().add(4 * q)) })
    });
    for (p, a) in acc.iter().enumerate() {
        let at = p * out.step;
        let mut v = [0f32; BLOCK];
        for q in 0..4 {
            let mut s = vaddq_f32(a[q], bias[q]);
            if out.relu && out.residual.is_none() && !out.accumulate {
                s = vmaxq_f32(zero, s);
            }
            // SAFETY: `v` holds BLOCK floats.
            unsafe { vst1q_f32(v.as_mut_ptr().add(4 * q), s) };
        }
        let v = &mut v[..out.lanes];
        if out.residual.is_some() || out.accumulate {
            for (lane, v) in v.iter_mut().enumerate() {
                // The caller checked `(pixels - 1) * step + lanes <= r.len()`.
                *v += out.residual.map_or(0.0, |r| r[at + lane]);
                if out.accumulate {
                    // SAFETY: the caller vouches for `dst + p * step + lane`, lane < lanes.
                    *v += unsafe { *out.dst.add(at + lane) };
                }
                if out.relu {
                    *v = if *v < 0.0 { 0.0 } else { *v };
                }
            }
        }
        // SAFETY: the caller vouches for `dst + p * step + lane`, lane < lanes, and `v` is a
        // separate buffer.
        unsafe { std::ptr::copy_nonoverlapping(v.as_ptr(), out.dst.add(at), out.lanes) };
    }
}
