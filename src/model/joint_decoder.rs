//! The joint decoder: each of the B·N poses refined by K joint queries, each with its pose's own
//! joint as reference (J = 1, P = `joint_points`), self-attention mixing only one pose's joints;
//! poses `[B, N, K, 3]` and memory `[B, n_hor + n_ver, d]` -> refined joints `[B, N, K, 3]`.
//! Implements weights/CONTRACT.md, section 7 ("Decoders"): the joint decoder.
//! Kernels: those of `decoder_layer` (`raptr_kernels::DeformSampling`, which reads a sample's
//! memory for each of its N poses, `raptr_kernels::attention`, `raptr_kernels::LayerNorm` and
//! `raptr_kernels::FeedForward`); `joint_head`: an `nn::Mlp` on `raptr_kernels::conv::PackedConv`.

use super::decoder_layer::{refine, DecoderStack, LayerOutput};
use super::nn::Mlp;
use super::pseudo3d::Pseudo3dSampler;
use crate::config::Config;
use crate::error::Result;
use crate::weights::Scope;

/// The joint decoder: refines every pose with K joint queries, one reference joint each.
#[derive(Clone, Debug)]
pub(crate) struct JointDecoder {
    stack: DecoderStack,
    joint_head: Mlp,
    points: usize,
}

impl JointDecoder {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            stack: DecoderStack::load(vb, cfg, cfg.num_joints, cfg.joint_layers, cfg.joint_points)?,
            joint_head: Mlp::load(&vb.pp("joint_head"), &[d, d, d, 3])?,
            points: cfg.joint_points,
        })
    }

    /// `poses` `[b, n, K, 3]` (row-major, with b and n) against memory `[b, n_mem, d]` ->
    /// refined joints `[b, n, K, 3]`; `record` sees each layer.
    pub(crate) fn forward(
        &self,
        (poses, b, n): (&[f32], usize, usize),
        memory: &[f32],
        sampler: &Pseudo3dSampler,
        mut record: impl FnMut(LayerOutput),
    ) -> Result<Vec<f32>> {
        let k = self.stack.n;
        // Each pose's K joints are the queries of one set, each with its joint as reference.
        self.stack.forward(
            b * n,
            (poses.to_vec(), 1),
            (memory, b),
            sampler,
            |layer, tgt, mut reference, mask_logits| {
                refine(&mut reference, &self.joint_head.forward(tgt)?)?;
                record(LayerOutput {
                    layer,
                    reference: (&reference, [b, n, k, 3]),
                    score: None,
                    mask_logits: mask_logits
                        .as_deref()
                        .map(|m| (m, [b * n, k, self.points, 2])),
                });
                Ok(reference)
            },
        )
    }
}
