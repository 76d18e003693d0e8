"""A third PyTorch implementation of the RAPTR contract, with the variations a researcher might
write: the same modules and `state_dict` names as `raptr_ref.Raptr` (either loads the other's
weights strictly), the same math, other graph.

- Each level's positions are a 2D map `[1, d, rows, cols]` to which the level embedding is added
  as a `[1, d, 1, 1]` broadcast before flattening; both views' positions are concatenated once and
  expanded over the batch.
- Each decoder's query embedding is split into its halves (`torch.split`) and then expanded (the
  pose decoder's) or repeated (the joint decoder's) over the batch.
- The reference head is applied from the top level, and the initial references' logits are kept
  beside the sigmoid; references are refined with `log(x) - log(1 - x)` (clamped as the contract
  says) instead of the log of a ratio.
- The decoder layers run their own `forward`, driven from the top level.

`tests/onnx.rs` loads its ONNX exports by two torch versions (`python
weights/make_fixtures.py --only onnx-variant`), each against the outputs saved beside it.
"""

from __future__ import annotations

import torch

from raptr_ref import Raptr, sine_position, token_reference_points


def inverse_sigmoid_split(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """`raptr_ref.inverse_sigmoid` written as a difference of logs."""
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps)) - torch.log((1 - x).clamp(min=eps))


def position_map(rows: int, cols: int, d: int, embed: torch.Tensor) -> torch.Tensor:
    """The sine positions of one level as `[1, d, rows, cols]` plus `embed` (`[d]`) broadcast."""
    sine = sine_position(rows, cols, d, embed.dtype, embed.device)
    grid = sine.transpose(0, 1).reshape(1, d, rows, cols)
    return grid + embed.view(1, d, 1, 1)


class RaptrVariant(Raptr):
    """`Raptr` with the forward above: same weights, same outputs, other graph."""

    def forward(self, hor, ver):
        cfg = self.cfg
        B, d = hor.shape[0], cfg.d_model
        tokens, pos, refs, shapes = {}, {}, {}, {}
        for view, x in (("hor", hor), ("ver", ver)):
            levels = [proj(c) for proj, c in zip(self.input_proj, self.backbone(x))]
            shapes[view] = [tuple(p.shape[-2:]) for p in levels]
            tokens[view] = torch.cat([p.flatten(2).transpose(1, 2) for p in levels], 1)
            maps = [position_map(r, c, d, self.level_embed[s])
                    for s, (r, c) in enumerate(shapes[view])]
            pos[view] = torch.cat([m.flatten(2).transpose(1, 2) for m in maps], 1)
            pos[view] = pos[view].expand(B, -1, -1)
            refs[view] = torch.cat([token_reference_points(r, c, x.dtype, x.device)
                                    for r, c in shapes[view]], 0)[None].expand(B, -1, -1)
        memories = self.encoder(tokens["hor"], tokens["ver"], pos, refs, shapes, {})
        view_shapes = (shapes["hor"], shapes["ver"])

        pd = self.pose_decoder
        N, K = cfg.num_queries, cfg.num_joints
        qpos, tgt = torch.split(pd.query_embed.weight, d, dim=1)
        qpos, tgt = qpos[None].expand(B, -1, -1), tgt[None].expand(B, -1, -1)
        logits = pd.ref_pose_head(qpos).view(B, N, K, 3)
        ref = logits.sigmoid()
        score = None
        for layer in pd.layers:
            tgt, _ = layer(tgt, qpos, ref, memories, view_shapes)
            logits = inverse_sigmoid_split(ref) + pd.pose_head(tgt).view(B, N, K, 3)
            ref = logits.sigmoid()
            score = pd.class_head(tgt).squeeze(-1)

        jd = self.joint_decoder
        jpos, jtgt = torch.split(jd.query_embed.weight, d, dim=1)
        jpos, jtgt = jpos.repeat(B * N, 1, 1), jtgt.repeat(B * N, 1, 1)
        sample_of_query = torch.div(torch.arange(B * N, device=hor.device), N,
                                    rounding_mode="floor")
        jref = ref.flatten(0, 1).unsqueeze(2)
        for layer in jd.layers:
            jtgt, _ = layer(jtgt, jpos, jref, memories, view_shapes, sample_of_query)
            jref = (inverse_sigmoid_split(jref) + jd.joint_head(jtgt).unsqueeze(2)).sigmoid()
        return jref.reshape(B, N, K, 3), score.sigmoid()
