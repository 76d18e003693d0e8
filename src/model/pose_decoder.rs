//! The pose decoder: N pose queries, one sampling point per joint (J = P = K), each refining an
//! initial pose `σ(ref_pose_head(pos))`; memory `[B, n_hor + n_ver, d]` -> initial and final
//! joints `[B, N, K, 3]` (normalised) and their score logits `[B, N]`.
//! Implements weights/CONTRACT.md, section 7 ("Decoders"): the pose decoder.
//! Kernels: those of `decoder_layer` (`raptr_kernels::DeformSampling`, `raptr_kernels::attention`,
//! `raptr_kernels::LayerNorm`, `raptr_kernels::FeedForward`); the heads are `nn::Linear` and
//! `nn::Mlp`, on `raptr_kernels::conv::PackedConv`.

use candle_core::{Device, Tensor};
use candle_nn::ops::sigmoid;

use super::decoder_layer::{refine, DecoderStack, LayerOutput};
use super::nn::{Linear, Mlp};
use super::pseudo3d::Pseudo3dSampler;
use crate::config::Config;
use crate::error::Result;
use crate::weights::{Scope, INITIAL_LOGITS};

/// The pose decoder: N pose queries, one sampling point per joint.
#[derive(Clone, Debug)]
pub(crate) struct PoseDecoder {
    stack: DecoderStack,
    /// `ref_pose_head(query_pos)`, `[N, 3K]`: the initial references' logits, which depend on
    /// the weights alone.
    initial_logits: Tensor,
    pose_head: Mlp,
    class_head: Linear,
    joints: usize,
}

/// Result of the pose decoder.
pub(crate) struct Poses {
    /// Initial references `σ(ref_pose_head(pos))`, `[B, N, K, 3]`.
    pub reference0: Tensor,
    /// Final joints, `[B, N, K, 3]` normalised.
    pub joints: Tensor,
    /// Final classification logits, `[B, N]`.
    pub score_logits: Tensor,
}

impl PoseDecoder {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let (d, k) = (cfg.d_model, cfg.num_joints);
        let stack = DecoderStack::load(vb, cfg, cfg.num_queries, cfg.pose_layers, k)?;
        // An ONNX export that folded `ref_pose_head(query_pos)` into a constant holds only the
        // product (weights/README.md, "Folded forms"); it is used as it is.
        let initial_logits = if vb.has(INITIAL_LOGITS) && !vb.pp("ref_pose_head").has("weight") {
            vb.get(&[cfg.num_queries, 3 * k], INITIAL_LOGITS)
        } else {
            Linear::load(&vb.pp("ref_pose_head"), d, 3 * k)?
                .forward(&stack.pos.unsqueeze(0)?)?
                .squeeze(0)?
        };
        Ok(Self {
            stack,
            initial_logits,
            pose_head: Mlp::load(&vb.pp("pose_head"), &[d, d, d, 3 * k])?,
            class_head: Linear::load(&vb.pp("class_head"), d, 1)?,
            joints: k,
        })
    }

    pub(crate) fn forward(
        &self,
        memory: &Tensor,
        sampler: &Pseudo3dSampler,
        mut record: impl FnMut(LayerOutput),
    ) -> Result<Poses> {
        let b = memory.dim(0)?;
        let (n, k) = (self.stack.pos.dim(0)?, self.joints);
        let reference0 = sigmoid(&self.initial_logits)?
            .reshape((1, n, k, 3))?
            .broadcast_as((b, n, k, 3))?
            .contiguous()?;
        let mut score_logits = Tensor::zeros((b, n), candle_core::DType::F32, &Device::Cpu)?;
        let joints = self.stack.forward(
            b,
            reference0.clone(),
            memory,
            sampler,
            |layer, tgt, reference, mask_logits| {
                let delta = self.pose_head.forward(tgt)?.reshape((b, n, k, 3))?;
                let reference = refine(reference, &delta)?;
                score_logits = self.class_head.forward(tgt)?.squeeze(2)?;
                record(LayerOutput {
                    layer,
                    reference: &reference,
                    score: Some(&score_logits),
                    mask_logits: mask_logits.as_ref(),
                });
                Ok(reference)
            },
        )?;
        Ok(Poses {
            reference0,
            joints,
            score_logits,
        })
    }
}
