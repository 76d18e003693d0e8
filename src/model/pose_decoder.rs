//! The pose decoder: N pose queries, one sampling point per joint (J = P = K), each refining an
//! initial pose `σ(ref_pose_head(pos))`; memory `[B, n_hor + n_ver, d]` -> initial and final
//! joints `[B, N, K, 3]` (normalised) and their score logits `[B, N]`.
//! Implements weights/CONTRACT.md, section 7 ("Decoders"): the pose decoder.
//! Kernels: those of `decoder_layer` (`raptr_kernels::DeformSampling`, `raptr_kernels::attention`,
//! `raptr_kernels::LayerNorm`, `raptr_kernels::FeedForward`); the heads are `nn::Linear` and
//! `nn::Mlp`, on `raptr_kernels::conv::PackedConv`.

use raptr_kernels::conv::MapBuffers;

use super::decoder_layer::{refine, sigmoid, DecoderStack, LayerOutput};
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
    initial_logits: Vec<f32>,
    pose_head: Mlp,
    class_head: Linear,
    joints: usize,
}

/// Result of the pose decoder, row-major.
pub(crate) struct Poses {
    /// Initial references `σ(ref_pose_head(pos))`, `[B, N, K, 3]`.
    pub reference0: Vec<f32>,
    /// Final joints, `[B, N, K, 3]` normalised.
    pub joints: Vec<f32>,
    /// Final classification logits, `[B, N]`.
    pub score_logits: Vec<f32>,
}

impl PoseDecoder {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let (d, k, n) = (cfg.d_model, cfg.num_joints, cfg.num_queries);
        let stack = DecoderStack::load(vb, cfg, n, cfg.pose_layers, k)?;
        // An ONNX export that folded `ref_pose_head(query_pos)` into a constant holds only the
        // product (weights/README.md, "Folded forms"); it is used as it is.
        let initial_logits = if vb.has(INITIAL_LOGITS) && !vb.pp("ref_pose_head").has("weight") {
            vb.get(&[n, 3 * k], INITIAL_LOGITS)
                .flatten_all()?
                .to_vec1()?
        } else {
            Linear::load(&vb.pp("ref_pose_head"), d, 3 * k)?.forward(
                (&stack.pos, 1),
                None,
                false,
                &mut MapBuffers::default(),
            )?
        };
        Ok(Self {
            stack,
            initial_logits,
            pose_head: Mlp::load(&vb.pp("pose_head"), &[d, d, d, 3 * k])?,
            class_head: Linear::load(&vb.pp("class_head"), d, 1)?,
            joints: k,
        })
    }

    /// The poses of memory `[b, n_hor + n_ver, d]` (row-major); `record` sees each layer.
    pub(crate) fn forward(
        &self,
        (memory, b): (&[f32], usize),
        sampler: &Pseudo3dSampler,
        mut record: impl FnMut(LayerOutput),
    ) -> Result<Poses> {
        let (n, k) = (self.stack.n, self.joints);
        let initial: Vec<f32> = self.initial_logits.iter().map(|&x| sigmoid(x)).collect();
        let reference0 = initial.repeat(b);
        let mut score_logits = vec![0f32; b * n];
        let joints = self.stack.forward(
            b,
            (reference0.clone(), k),
            (memory, b),
            sampler,
            |layer, tgt, mut reference, mask_logits| {
                let delta = self.pose_head.forward(tgt)?;
                refine(&mut reference, &delta)?;
                let buffers = &mut MapBuffers::default();
                score_logits = self.class_head.forward((tgt, b), None, false, buffers)?;
                record(LayerOutput {
                    layer,
                    reference: (&reference, [b, n, k, 3]),
                    score: Some((&score_logits, [b, n])),
                    mask_logits: mask_logits.as_deref().map(|m| (m, [b, n, k, 2])),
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
