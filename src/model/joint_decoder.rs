//! The joint decoder: each of the B·N poses refined by K joint queries, each with its pose's own
//! joint as reference (J = 1, P = `joint_points`), self-attention mixing only one pose's joints;
//! poses `[B, N, K, 3]` and memory `[B, n_hor + n_ver, d]` -> refined joints `[B, N, K, 3]`.
//! Implements weights/CONTRACT.md, section 7 ("Decoders"): the joint decoder.
//! Kernels: those of `decoder_layer` (`raptr_kernels::DeformSampling`, which reads a sample's
//! memory for each of its N poses, `raptr_kernels::attention`, `raptr_kernels::LayerNorm` and
//! `raptr_kernels::FeedForward`); `joint_head`: an `nn::Mlp` on `raptr_kernels::conv::PackedConv`.

use candle_core::Tensor;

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
}

impl JointDecoder {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            stack: DecoderStack::load(vb, cfg, cfg.num_joints, cfg.joint_layers, cfg.joint_points)?,
            joint_head: Mlp::load(&vb.pp("joint_head"), &[d, d, d, 3])?,
        })
    }

    /// `poses` `[B, N, K, 3]` -> refined joints `[B, N, K, 3]`.
    pub(crate) fn forward(
        &self,
        poses: &Tensor,
        memory: &Tensor,
        sampler: &Pseudo3dSampler,
        mut record: impl FnMut(LayerOutput),
    ) -> Result<Tensor> {
        let (b, n, k, _) = poses.dims4()?;
        let reference = self.stack.forward(
            b * n,
            poses.reshape((b * n, k, 1, 3))?,
            memory,
            sampler,
            |layer, tgt, reference, mask_logits| {
                let reference = refine(reference, &self.joint_head.forward(tgt)?.unsqueeze(2)?)?;
                let joints = reference.reshape((b, n, k, 3))?;
                record(LayerOutput {
                    layer,
                    reference: &joints,
                    score: None,
                    mask_logits: mask_logits.as_ref(),
                });
                Ok(reference)
            },
        )?;
        Ok(reference.reshape((b, n, k, 3))?)
    }
}
