//! The joint decoder (contract section 7): K joint queries per pose refining each joint.

use candle_core::Tensor;

use super::decoder_layer::{refine, split_queries, DecoderLayer, LayerOutput};
use super::nn::Mlp;
use super::pseudo3d::DecoderGeometry;
use crate::config::Config;
use crate::error::Result;
use crate::weights::Scope;

/// The joint decoder: refines every pose with K joint queries, one reference joint each.
#[derive(Clone, Debug)]
pub(crate) struct JointDecoder {
    query_pos: Tensor,
    query_tgt: Tensor,
    joint_head: Mlp,
    layers: Vec<DecoderLayer>,
}

impl JointDecoder {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let d = cfg.d_model;
        let (query_pos, query_tgt) = split_queries(vb, cfg.num_joints, d)?;
        let layers = (0..cfg.joint_layers)
            .map(|i| DecoderLayer::load(&vb.pp("layers").pp(i), cfg, cfg.joint_points))
            .collect::<Result<_>>()?;
        Ok(Self {
            query_pos,
            query_tgt,
            joint_head: Mlp::load(&vb.pp("joint_head"), &[d, d, d, 3])?,
            layers,
        })
    }

    /// `poses` `[B, N, K, 3]` -> refined joints `[B, N, K, 3]`.
    pub(crate) fn forward(
        &self,
        poses: &Tensor,
        memory: &Tensor,
        geom: &DecoderGeometry,
        mut record: impl FnMut(LayerOutput),
    ) -> Result<Tensor> {
        let (b, n, k, _) = poses.dims4()?;
        let d = self.query_pos.dim(1)?;
        let pos = self
            .query_pos
            .unsqueeze(0)?
            .broadcast_as((b * n, k, d))?
            .contiguous()?;
        let mut tgt = self
            .query_tgt
            .unsqueeze(0)?
            .broadcast_as((b * n, k, d))?
            .contiguous()?;
        let mut reference = poses.reshape((b * n, k, 1, 3))?;
        for (i, layer) in self.layers.iter().enumerate() {
            let (t, mask_logits) = layer.forward(&tgt, &pos, &reference, memory, geom)?;
            tgt = t;
            reference = refine(&reference, &self.joint_head.forward(&tgt)?.unsqueeze(2)?)?;
            let joints = reference.reshape((b, n, k, 3))?;
            record(LayerOutput {
                layer: i,
                reference: &joints,
                score: None,
                mask_logits: mask_logits.as_ref(),
            });
        }
        Ok(reference.reshape((b, n, k, 3))?)
    }
}
