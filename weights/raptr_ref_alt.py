"""A second PyTorch implementation of the RAPTR contract, written the way much DETR-family
training code is: the same modules and `state_dict` names as `raptr_ref.Raptr` (either loads the
other's weights strictly), a different forward.

- The decoder layers are driven from the top-level module: the decoders' own `forward` never
  runs, so exporters see `pose_decoder.layers.0` called from the root.
- The references are refined there too, outside the decoders.
- Self-attention is written out: the pose decoder's as separate q, k and v products of slices of
  `in_proj_weight`, the joint decoder's through `F.multi_head_attention_forward`.
- The encoder's positions are built once per view and level outside the loop.

`tests/onnx.rs` loads its ONNX exports (`python weights/make_fixtures.py`) to check that raptr's
import follows the data flow rather than one module structure.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from raptr_ref import (HOR_AXES, VER_AXES, Raptr, inverse_sigmoid, sine_position,
                       token_reference_points)


def attention_explicit(mha: torch.nn.MultiheadAttention, q, v):
    """`mha(q, q, v)` (batch first) as three products with slices of the in-projection."""
    d, h = mha.embed_dim, mha.num_heads
    w, b = mha.in_proj_weight, mha.in_proj_bias
    query = F.linear(q, w[:d], b[:d])
    key = F.linear(q, w[d:2 * d], b[d:2 * d])
    value = F.linear(v, w[2 * d:], b[2 * d:])
    B, N, _ = query.shape

    def heads(x):
        return x.reshape(B, N, h, d // h).transpose(1, 2)

    scores = heads(query) @ heads(key).transpose(-1, -2) / math.sqrt(d // h)
    out = (scores.softmax(-1) @ heads(value)).transpose(1, 2).reshape(B, N, d)
    return F.linear(out, mha.out_proj.weight, mha.out_proj.bias)


def attention_functional(mha: torch.nn.MultiheadAttention, q, v):
    """`mha(q, q, v)` (batch first) through `F.multi_head_attention_forward`."""
    q_t, v_t = q.transpose(0, 1), v.transpose(0, 1)
    out, _ = F.multi_head_attention_forward(
        q_t, q_t, v_t, mha.embed_dim, mha.num_heads, mha.in_proj_weight, mha.in_proj_bias,
        None, None, False, 0.0, mha.out_proj.weight, mha.out_proj.bias, training=False,
        need_weights=False)
    return out.transpose(0, 1)


def run_layer(layer, attention, tgt, pos, ref, memories, view_shapes, sample_of_query=None):
    """One decoder layer (self-attention, pseudo-3D cross-attention, FFN) from the outside."""
    tgt = layer.norm1(tgt + attention(layer.self_attn, tgt + pos, tgt))
    values = layer.cross_attn.project_values(memories)
    a, _ = layer.cross_attn(tgt + pos, ref, values, view_shapes, (HOR_AXES, VER_AXES),
                            sample_of_query)
    tgt = layer.norm2(tgt + a)
    return layer.norm3(tgt + layer.linear2(F.relu(layer.linear1(tgt))))


class RaptrAlt(Raptr):
    """`Raptr` with the forward above: same weights, same outputs, other graph."""

    def forward(self, hor, ver):
        cfg = self.cfg
        B, d = hor.shape[0], cfg.d_model
        tokens, pos, refs, shapes = {}, {}, {}, {}
        for view, x in (("hor", hor), ("ver", ver)):
            levels = [proj(c) for proj, c in zip(self.input_proj, self.backbone(x))]
            shapes[view] = [tuple(p.shape[-2:]) for p in levels]
            tokens[view] = torch.cat([p.flatten(2).transpose(1, 2) for p in levels], 1)
            pos[view] = torch.cat([
                sine_position(r, c, d, x.dtype, x.device)[None]
                + self.level_embed[None].expand(B, -1, -1)[:, s:s + 1]
                for s, (r, c) in enumerate(shapes[view])], 1)
            refs[view] = torch.cat([token_reference_points(r, c, x.dtype, x.device)
                                    for r, c in shapes[view]], 0)[None].expand(B, -1, -1)
        memories = self.encoder(tokens["hor"], tokens["ver"], pos, refs, shapes, {})
        view_shapes = (shapes["hor"], shapes["ver"])

        pd = self.pose_decoder
        N, K = cfg.num_queries, cfg.num_joints
        qe = pd.query_embed.weight[None].expand(B, -1, -1)
        qpos, tgt = qe[..., :d], qe[..., d:]
        ref = torch.sigmoid(pd.ref_pose_head(qpos)).view(B, N, K, 3)
        score = None
        for layer in pd.layers:
            tgt = run_layer(layer, attention_explicit, tgt, qpos, ref, memories, view_shapes)
            ref = torch.sigmoid(inverse_sigmoid(ref) + pd.pose_head(tgt).view(B, N, K, 3))
            score = pd.class_head(tgt)[..., 0]

        jd = self.joint_decoder
        je = jd.query_embed.weight[None].expand(B * N, -1, -1)
        jpos, jtgt = je[..., :d], je[..., d:]
        sample_of_query = torch.arange(B, device=hor.device).repeat_interleave(N)
        jref = ref.reshape(B * N, K, 1, 3)
        for layer in jd.layers:
            jtgt = run_layer(layer, attention_functional, jtgt, jpos, jref, memories, view_shapes,
                             sample_of_query)
            jref = torch.sigmoid(inverse_sigmoid(jref) + jd.joint_head(jtgt)[:, :, None])
        return jref.view(B, N, K, 3), torch.sigmoid(score)
