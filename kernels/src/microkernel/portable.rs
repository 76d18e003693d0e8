//! The portable tile: up to 4 pixels x 16 output channels in plain Rust, for any CPU and as the
//! reference of the SIMD tiles; multiply-adds are fused where the target's baseline has FMA
//! (aarch64), separate elsewhere (a fused one would be a library call).

use super::{by_pixels, TileInput, TileOutput};
use crate::isa::{mul_add, BASELINE_FMA};

/// Output channels of the tile.
const BLOCK: usize = 16;

/// # Safety
/// As [`super::TileFn`]: `pixels` is 1 to 4 and every access is in bounds.
pub(super) unsafe fn tile(pixels: usize, t: &TileInput, out: &TileOutput) {
    // SAFETY: forwarded from the caller.
    unsafe { by_pixels!(pixels, tile_n, t, out, [1, 2, 3, 4]) }
}

/// # Safety
/// As [`tile`].
unsafe fn tile_n<const PIXELS: usize>(t: &TileInput, out: &TileOutput) {
    let mut acc = [[0f32; BLOCK]; PIXELS];
    let mut rows = t.weights.chunks_exact(BLOCK);
    for &tap in t.taps {
        for ci in 0..t.channels {
            let w = rows.next().expect("checked by the caller");
            for (p, acc) in acc.iter_mut().enumerate() {
                let x = t.input[t.base + tap + p * t.step + ci];
                for (a, &w) in acc.iter_mut().zip(w) {
                    *a = mul_add::<BASELINE_FMA>(x, w, *a);
                }
            }
        }
    }
    for (p, acc) in acc.iter().enumerate() {
        // SAFETY: the caller vouches for `dst + p * step + lane`, lane < lanes, and that
        // nothing else touches it during the call.
        let dst = unsafe { std::slice::from_raw_parts_mut(out.dst.add(p * out.step), out.lanes) };
        let res = out.residual.map(|r| &r[p * out.step..][..out.lanes]);
        for (lane, d) in dst.iter_mut().enumerate() {
            let earlier = if out.accumulate { *d } else { 0.0 };
            let bias = out.bias.map_or(0.0, |b| b[lane]);
            let v = acc[lane] + bias + res.map_or(0.0, |r| r[lane]) + earlier;
            // `v < 0` is false for NaN: NaN stays NaN, as PyTorch's ReLU keeps it.
            *d = if out.relu && v < 0.0 { 0.0 } else { v };
        }
    }
}
