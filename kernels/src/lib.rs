//! Deformable attention kernels for raptr, as candle custom ops.
//!
//! Two ops serve both attentions of RAPTR (contract sections 4 to 6):
//!
//! - [`DeformSampling`]: bilinear sampling of a multi-view, multi-level value at 2D or 3D
//!   locations, weighted and summed over views, levels and points. With one view and 2D
//!   locations it is Deformable DETR's multi-scale deformable attention core (the cross-view
//!   encoder); with two views and 3D locations projected onto each view's (col, row) axes it is
//!   the pseudo-3D deformable attention core (both decoders). Any number of views V >= 1 works.
//! - [`apply_view_mask`]: the hard view-selection mask and its redistribution rule.
//!
//! [`conv`] holds the backbone's convolution (NHWC maps with a zero border, packed weights, a
//! direct convolution with fused bias, residual and ReLU) and its max-pool; [`LayerNorm`] and
//! [`FeedForward`] (a transformer layer's norms and FFN fused per chunk of tokens) are built
//! on its products.
//!
//! Every kernel has one implementation per instruction set ([`Isa`]: AVX-512, AVX2+FMA, NEON
//! and a portable one), chosen once as a [`KernelPath`] when a kernel is built, never by global
//! state; a path the CPU cannot run cannot be made. The convolution's tile shape and weight
//! packing belong to each path ([`ConvKernel`]).
//!
//! Each op has a naive scalar twin (`naive`, behind the `testing` feature) written straight from
//! the contract's formulas; the tests hold one against the other. CPU kernels run in parallel
//! over batch, queries and heads (rayon) with f32 accumulation; f16 and bf16 inputs are accepted
//! and converted at the boundary.
//! GPU kernels belong behind the `cuda` feature (none is written yet: on a CUDA tensor the ops
//! return candle's "no cuda implementation" error).

mod attention;
pub mod conv;
mod error;
mod feed_forward;
mod isa;
mod mask;
mod math;
mod microkernel;
#[cfg(feature = "testing")]
pub mod naive;
mod norm;
mod sampling;

pub use attention::{attention, AttentionShape};
pub use error::ShapeError;
pub use feed_forward::FeedForward;
pub use isa::{mul_add, Isa, KernelPath, PathError, Vectorized, BASELINE_FMA, KERNELS_VAR};
pub use mask::apply_view_mask;
pub use microkernel::ConvKernel;
pub use norm::LayerNorm;
pub use sampling::{DeformSampling, SamplingShape, ViewLayout};

/// Borrows the f32 data of a contiguous CPU storage, or says why it cannot.
fn f32_slice<'a>(
    storage: &'a candle_core::CpuStorage,
    layout: &candle_core::Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let data = match storage {
        candle_core::CpuStorage::F32(data) => data.as_slice(),
        _ => candle_core::bail!("{what}: expected f32 storage"),
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

/// Converts a tensor to contiguous f32 (a no-op when it already is).
fn as_f32(t: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    t.to_dtype(candle_core::DType::F32)?.contiguous()
}
