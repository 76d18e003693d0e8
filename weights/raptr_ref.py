"""PyTorch reference of RAPTR, written block by block from the model contract (`weights/CONTRACT.md`).

This module defines what the raptr engine computes. It is plain PyTorch: the deformable attentions
use `torch.nn.functional.grid_sample` (no custom kernel) and take any number of views. Module and
parameter names are the contract's tensor names (section 9), so `state_dict()` is the weight file.

Shapes use the contract's letters: B batch, T frames, d model width, M heads, S levels, N pose
queries, K joints, P points, V views.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

COCO17 = [
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee",
    "right_knee", "left_ankle", "right_ankle",
]
HIBER14 = [
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
    "left_wrist", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle",
]

# Which normalised radar axes (0 = u_x, 1 = u_y, 2 = u_z) a view's (cols, rows) follow.
HOR_AXES = (0, 2)
VER_AXES = (1, 2)


def identity_preprocess() -> dict:
    return {"log": False, "nan_fill": 0.0, "mean": 0.0, "std": 1.0}


@dataclass
class RaptrConfig:
    """The hyper-parameters of contract section 1, stored as JSON under `raptr_config`."""

    num_frames: int
    hor_shape: list
    ver_shape: list
    num_joints: int
    backbone_width: int
    d_model: int
    ffn_dim: int
    num_heads: int
    num_levels: int
    enc_layers: int
    pose_layers: int
    joint_layers: int
    num_queries: int
    enc_points: int
    joint_points: int
    view_selection: bool
    joint_names: list
    preprocess: dict = field(default_factory=lambda: {"hor": identity_preprocess(),
                                                      "ver": identity_preprocess()})
    # Per recording day ("5": {"hor": ..., "ver": ...}), replacing `preprocess` for that day.
    preprocess_days: dict = field(default_factory=dict)

    def to_json_dict(self) -> dict:
        d = asdict(self)
        if not d["preprocess_days"]:
            del d["preprocess_days"]
        return d

    @staticmethod
    def from_json_dict(d: dict) -> "RaptrConfig":
        return RaptrConfig(**d)


# MMVR's per-recording-day statistics of log power, `[mean, std, fill]` per view, as RETR
# publishes them (merlresearch/radar-detection-transformer, src/data/parameters_mmvr.py, "log").
MMVR_DAY_STATS = {
    1: ([16.960394, 0.692299, 16.7724015], [16.32582, 0.349976, 16.2401325]),
    2: ([16.817587, 0.6483415, 16.648621], [16.2357635, 0.3443265, 16.1518635]),
    3: ([17.0186955, 0.659736, 16.869542], [16.2680575, 0.3542815, 16.1811535]),
    4: ([16.988422, 0.662135, 16.854984], [16.319226, 0.347051, 16.232049]),
    5: ([17.23707433, 0.6941855, 17.20214033], [16.25712, 0.3501785, 16.16201783]),
    6: ([17.44662217, 0.728421167, 17.35113917], [16.48744817, 0.470643167, 16.38629933]),
    7: ([17.400411, 0.7200304, 17.2721078], [16.4136032, 0.3834116, 16.3314904]),
    8: ([17.20884433, 0.65117, 17.12116167], [16.36920583, 0.454043667, 16.2478865]),
    9: ([17.32051283, 0.6972665, 17.23463217], [16.28867517, 0.398043333, 16.193245]),
}


def mmvr_preprocess(day: int) -> dict:
    """RETR's preprocessing of recording day `day`: log, NaN fill, then (x - mean) / std."""
    view = lambda m, s, fill: {"log": True, "nan_fill": fill, "mean": m, "std": s}
    hor, ver = MMVR_DAY_STATS[day]
    return {"hor": view(*hor), "ver": view(*ver)}


def mmvr_preprocess_days() -> dict:
    """Every MMVR day's preprocessing, keyed as the config's `preprocess_days`."""
    return {str(day): mmvr_preprocess(day) for day in MMVR_DAY_STATS}


def preset(name: str) -> RaptrConfig:
    """The presets of contract section 1, plus small ones for fixtures and the demo."""
    common = dict(num_frames=4, backbone_width=64, d_model=128, ffn_dim=1024, num_heads=8,
                  num_levels=3, enc_layers=3, pose_layers=2, joint_layers=3, num_queries=10,
                  enc_points=4, joint_points=4, view_selection=True)
    small = dict(num_frames=4, backbone_width=8, d_model=32, ffn_dim=64, num_heads=4, num_levels=3,
                 num_queries=4, enc_points=2, joint_points=2, view_selection=True)
    if name == "hiber":
        return RaptrConfig(hor_shape=[160, 200], ver_shape=[160, 200], num_joints=14,
                           joint_names=HIBER14, **common)
    if name == "mmvr":
        # MMVR: each recording day normalised with its own statistics (RETR's table); day 5's
        # for inputs without a day.
        return RaptrConfig(hor_shape=[256, 128], ver_shape=[256, 128], num_joints=17,
                           joint_names=COCO17, preprocess=mmvr_preprocess(5),
                           preprocess_days=mmvr_preprocess_days(), **common)
    if name == "mmvr-demo":
        # The bundled demo model: MMVR's maps, joints and preprocessing, tiny widths.
        return RaptrConfig(hor_shape=[256, 128], ver_shape=[256, 128], num_joints=17,
                           joint_names=COCO17, enc_layers=1, pose_layers=2, joint_layers=2,
                           preprocess=mmvr_preprocess(5), preprocess_days=mmvr_preprocess_days(),
                           **{**small, "num_queries": 10})
    if name == "tiny":
        return RaptrConfig(hor_shape=[32, 48], ver_shape=[32, 40], num_joints=5,
                           joint_names=["head", "left_hand", "right_hand", "left_foot", "right_foot"],
                           enc_layers=1, pose_layers=1, joint_layers=1,
                           **{**small, "backbone_width": 6})
    if name == "micro":
        # The ONNX import fixtures: every block, two pose-decoder layers, small (32 rows: the
        # coarsest level keeps 2 cells, which GroupNorm needs at batch 1).
        return RaptrConfig(hor_shape=[32, 40], ver_shape=[32, 36], num_joints=5,
                           joint_names=["head", "left_hand", "right_hand", "left_foot", "right_foot"],
                           enc_layers=1, pose_layers=2, joint_layers=1,
                           **{**small, "num_frames": 2, "backbone_width": 2, "ffn_dim": 32,
                              "num_queries": 3})
    if name == "mmvr-small":
        pre = {"hor": {"log": True, "nan_fill": 1.5, "mean": 0.8, "std": 0.6},
               "ver": {"log": True, "nan_fill": 0.5, "mean": 0.7, "std": 0.5}}
        return RaptrConfig(hor_shape=[64, 32], ver_shape=[64, 32], num_joints=17,
                           joint_names=COCO17, enc_layers=2, pose_layers=2, joint_layers=2,
                           preprocess=pre, **{**small, "backbone_width": 4})
    raise ValueError(f"unknown preset {name!r}; known: tiny, micro, mmvr-small, mmvr-demo, mmvr, hiber")


def inverse_sigmoid(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=1e-5) / (1 - x).clamp(min=1e-5))


def preprocess(x: torch.Tensor, p: dict) -> torch.Tensor:
    """Contract section 2: optional log, then NaN (and +-inf) fill, then (x - mean) / std."""
    if p["log"]:
        x = torch.log(x)
    fill = torch.full_like(x, p["nan_fill"])
    x = torch.where(torch.isfinite(x), x, fill)
    return (x - p["mean"]) / p["std"]


class MLP(nn.Module):
    """Linear layers with ReLU between them (`layers.{i}`)."""

    def __init__(self, dim_in: int, dim_hidden: int, dim_out: int, num_layers: int):
        super().__init__()
        dims = [dim_in] + [dim_hidden] * (num_layers - 1) + [dim_out]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i + 1 < len(self.layers):
                x = F.relu(x)
        return x


# ----------------------------------------------------------------------------------------------
# Backbone, input projection, positions


class Backbone(nn.Module):
    """torchvision ResNet-18 with a T-channel `conv1`; returns layer2, layer3, layer4."""

    def __init__(self, cfg: RaptrConfig):
        super().__init__()
        net = torchvision.models.resnet18(weights=None)
        w = cfg.backbone_width
        if w != 64:
            _rescale_resnet(net, w)
        net.conv1 = nn.Conv2d(cfg.num_frames, w, 7, stride=2, padding=3, bias=False)
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c3, c4, c5]


def _rescale_resnet(net: nn.Module, w: int):
    """Rebuild a torchvision ResNet-18 with base width w (stages w, 2w, 4w, 8w), same names."""
    widths = [w, 2 * w, 4 * w, 8 * w]
    net.bn1 = nn.BatchNorm2d(w)
    cin = w
    for li, cout in enumerate(widths):
        layer = getattr(net, f"layer{li + 1}")
        for bi, block in enumerate(layer):
            stride = 2 if (li > 0 and bi == 0) else 1
            block.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            block.bn1 = nn.BatchNorm2d(cout)
            block.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            block.bn2 = nn.BatchNorm2d(cout)
            if block.downsample is not None:
                block.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                                 nn.BatchNorm2d(cout))
            cin = cout


def sine_position(rows: int, cols: int, d: int, dtype, device) -> torch.Tensor:
    """DETR PositionEmbeddingSine(d/2, 10000, normalize, 2*pi) with Deformable DETR's -0.5.

    Returns `[rows*cols, d]`, channels `cat(pos_y, pos_x)`, tokens row-major.
    """
    npf = d // 2
    eps, scale = 1e-6, 2 * math.pi
    y = torch.arange(1, rows + 1, dtype=dtype, device=device)[:, None].expand(rows, cols)
    x = torch.arange(1, cols + 1, dtype=dtype, device=device)[None, :].expand(rows, cols)
    y = (y - 0.5) / (rows + eps) * scale
    x = (x - 0.5) / (cols + eps) * scale
    dim_t = torch.arange(npf, dtype=dtype, device=device)
    dim_t = 10000.0 ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / npf)
    px = x[..., None] / dim_t
    py = y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=3).flatten(2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=3).flatten(2)
    return torch.cat((py, px), dim=2).reshape(rows * cols, d)


def token_reference_points(rows: int, cols: int, dtype, device) -> torch.Tensor:
    """Each token's own normalised pixel centre (x=col, y=row), `[rows*cols, 2]`."""
    y = (torch.arange(rows, dtype=dtype, device=device) + 0.5) / rows
    x = (torch.arange(cols, dtype=dtype, device=device) + 0.5) / cols
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    return torch.stack((xx, yy), -1).reshape(-1, 2)


# ----------------------------------------------------------------------------------------------
# Attention cores (the math the engine's kernels implement)


def sample_bilinear(value: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
    """grid_sample, bilinear, zeros outside, align_corners=False.

    value `[N, C, rows, cols]`, loc `[N, Q, P, 2]` normalised (x=col, y=row) -> `[N, C, Q, P]`.
    """
    return F.grid_sample(value, 2 * loc - 1, mode="bilinear", padding_mode="zeros",
                         align_corners=False)


def ms_deform_attn_core(value, shapes, loc, weights):
    """Deformable DETR's sampling core.

    value `[B, n, M, Dh]` (levels flattened row-major, in order), shapes `[(rows, cols)] * S`,
    loc `[B, Q, M, S, P, 2]` normalised (x, y), weights `[B, Q, M, S, P]` -> `[B, Q, M*Dh]`.
    """
    B, _, M, Dh = value.shape
    Q = loc.shape[1]
    out = value.new_zeros(B * M, Dh, Q)
    start = 0
    for s, (rows, cols) in enumerate(shapes):
        v = value[:, start:start + rows * cols].permute(0, 2, 3, 1).reshape(B * M, Dh, rows, cols)
        start += rows * cols
        g = loc[:, :, :, s].permute(0, 2, 1, 3, 4).flatten(0, 1)
        w = weights[:, :, :, s].permute(0, 2, 1, 3).flatten(0, 1)
        out = out + (sample_bilinear(v, g) * w[:, None]).sum(-1)
    return out.view(B, M * Dh, Q).transpose(1, 2)


def pseudo3d_attn_core(values, view_shapes, view_axes, loc, weights):
    """Pseudo-3D sampling core (contract section 5) for V >= 1 views.

    values: per view `[B, n_v, M, Dh]`; view_shapes: per view `[(rows, cols)] * S`;
    view_axes: per view the (col axis, row axis) into the 3D location;
    loc `[B, Q, M, S, P, 3]` normalised (u_x, u_y, u_z); weights `[B, Q, M, S, P, V]`.
    Returns `[B, Q, M*Dh]`.
    """
    out = 0
    for v, (value, shapes, (ax_col, ax_row)) in enumerate(zip(values, view_shapes, view_axes)):
        loc2 = torch.stack((loc[..., ax_col], loc[..., ax_row]), -1)
        out = out + ms_deform_attn_core(value, shapes, loc2, weights[..., v])
    return out


def apply_view_mask(a: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Hard view selection (contract section 6), generalised to V views.

    a `[B, Q, M, S, P, V]` softmaxed weights, keep `[B, Q, P, V]` bool (shared by heads and levels).
    Per point, the weight of dropped views is split evenly over the point's kept views. A point
    with no kept view gives its mass to the head's pool, which is split evenly over every kept
    entry of the head (all levels, points, views). A head with no kept entry gets all zeros.
    """
    keep = keep[:, :, None, None]  # [B, Q, 1, 1, P, V]
    keep_f = keep.to(a.dtype)
    kept_per_point = keep_f.sum(-1, keepdim=True)
    dropped = (a * (1 - keep_f)).sum(-1, keepdim=True)
    moved = torch.where(keep, a + dropped / kept_per_point.clamp(min=1), torch.zeros_like(a))
    dead_point = (kept_per_point == 0).to(a.dtype)
    pool = (a.sum(-1, keepdim=True) * dead_point).sum(dim=(3, 4, 5), keepdim=True)
    kept_per_head = (keep_f.expand_as(a)).sum(dim=(3, 4, 5), keepdim=True)
    share = pool / kept_per_head.clamp(min=1)
    return torch.where(keep, moved + share, torch.zeros_like(a))


# ----------------------------------------------------------------------------------------------
# Attention modules


class MSDeformAttn(nn.Module):
    """Deformable DETR's multi-scale deformable attention (contract section 4)."""

    def __init__(self, d: int, heads: int, levels: int, points: int):
        super().__init__()
        self.heads, self.levels, self.points = heads, levels, points
        self.sampling_offsets = nn.Linear(d, heads * levels * points * 2)
        self.attention_weights = nn.Linear(d, heads * levels * points)
        self.value_proj = nn.Linear(d, d)
        self.output_proj = nn.Linear(d, d)

    def forward(self, query, ref, value, shapes):
        """query `[B, Q, d]`, ref `[B, Q, 2]` (x, y), value `[B, n, d]` on `shapes`."""
        B, Q, d = query.shape
        M, S, P = self.heads, self.levels, self.points
        v = self.value_proj(value).view(B, -1, M, d // M)
        off = self.sampling_offsets(query).view(B, Q, M, S, P, 2)
        norm = query.new_tensor([[c, r] for r, c in shapes])
        loc = ref[:, :, None, None, None, :] + off / norm[None, None, None, :, None, :]
        w = self.attention_weights(query).view(B, Q, M, S * P).softmax(-1).view(B, Q, M, S, P)
        return self.output_proj(ms_deform_attn_core(v, shapes, loc, w))


class Pseudo3DAttn(nn.Module):
    """Pseudo-3D deformable attention (contract sections 5 and 6)."""

    def __init__(self, d: int, heads: int, levels: int, points: int, views: int,
                 view_selection: bool):
        super().__init__()
        self.heads, self.levels, self.points, self.views = heads, levels, points, views
        self.sampling_offsets = nn.Linear(d, heads * levels * points * 3)
        self.attention_weights = nn.Linear(d, heads * levels * points * views)
        self.value_proj = nn.Linear(d, d)
        self.output_proj = nn.Linear(d, d)
        self.view_mask = MLP(d, d, points * views, 2) if view_selection else None

    def project_values(self, memories):
        """value_proj of each view's memory `[B, n_v, d]` -> `[B, n_v, M, Dh]`."""
        return [self.value_proj(m).view(m.shape[0], m.shape[1], self.heads, -1) for m in memories]

    def forward(self, query, ref, values, view_shapes, view_axes, sample_of_query=None):
        """query `[Bq, Q, d]`; ref `[Bq, Q, J, 3]` with P a multiple of J (point p uses reference
        p // (P // J)); values from `project_values`, indexed by `sample_of_query` when several
        queries batches share one sample. Returns (output `[Bq, Q, d]`, view-mask logits
        `[Bq, Q, P, V]` or None)."""
        Bq, Q, d = query.shape
        M, S, P, V = self.heads, self.levels, self.points, self.views
        if sample_of_query is not None:
            values = [v[sample_of_query] for v in values]
        J = ref.shape[2]
        ref_p = ref.repeat_interleave(P // J, dim=2)  # [Bq, Q, P, 3]
        norm = axis_normalizer(view_shapes, view_axes, query.dtype, query.device)  # [S, 3]
        off = self.sampling_offsets(query).view(Bq, Q, M, S, P, 3)
        loc = ref_p[:, :, None, None] + off / norm[None, None, None, :, None, :]
        a = self.attention_weights(query).view(Bq, Q, M, S * P * V).softmax(-1)
        a = a.view(Bq, Q, M, S, P, V)
        logits = None
        if self.view_mask is not None:
            logits = self.view_mask(query).view(Bq, Q, P, V)
            a = apply_view_mask(a, logits > 0)
        out = pseudo3d_attn_core(values, view_shapes, view_axes, loc, a)
        return self.output_proj(out), logits


def axis_normalizer(view_shapes, view_axes, dtype, device) -> torch.Tensor:
    """Bins per 3D axis and level, `[S, 3]`: an axis takes its size from the first view on it."""
    S = len(view_shapes[0])
    sizes = [[None, None, None] for _ in range(S)]
    for shapes, (ax_col, ax_row) in zip(view_shapes, view_axes):
        for s, (rows, cols) in enumerate(shapes):
            if sizes[s][ax_col] is None:
                sizes[s][ax_col] = cols
            if sizes[s][ax_row] is None:
                sizes[s][ax_row] = rows
    for s in range(S):
        for a in range(3):
            if sizes[s][a] is None:
                sizes[s][a] = 1  # an axis no view sees: offsets on it are not scaled
    return torch.tensor(sizes, dtype=dtype, device=device)


# ----------------------------------------------------------------------------------------------
# Encoder and decoders


class EncoderLayer(nn.Module):
    def __init__(self, cfg: RaptrConfig):
        super().__init__()
        d = cfg.d_model
        self.cross_attn = MSDeformAttn(d, cfg.num_heads, cfg.num_levels, cfg.enc_points)
        self.norm1 = nn.LayerNorm(d)
        self.linear1 = nn.Linear(d, cfg.ffn_dim)
        self.linear2 = nn.Linear(cfg.ffn_dim, d)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, x_hor, x_ver, p_hor, p_ver, r_hor, r_ver, s_hor, s_ver):
        a_hor = self.cross_attn(x_hor + p_hor, r_hor, x_ver, s_ver)
        a_ver = self.cross_attn(x_ver + p_ver, r_ver, x_hor, s_hor)
        out = []
        for x, a in ((x_hor, a_hor), (x_ver, a_ver)):
            x = self.norm1(x + a)
            x = self.norm2(x + self.linear2(F.relu(self.linear1(x))))
            out.append(x)
        return out


class Encoder(nn.Module):
    def __init__(self, cfg: RaptrConfig):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.enc_layers))

    def forward(self, x_hor, x_ver, pos, refs, shapes, out):
        for i, layer in enumerate(self.layers):
            x_hor, x_ver = layer(x_hor, x_ver, pos["hor"], pos["ver"], refs["hor"], refs["ver"],
                                 shapes["hor"], shapes["ver"])
            out[f"enc.{i}.hor"], out[f"enc.{i}.ver"] = x_hor, x_ver
        return x_hor, x_ver


class DecoderLayer(nn.Module):
    """Self-attention, pseudo-3D cross-attention, FFN, each with a residual and LayerNorm."""

    def __init__(self, cfg: RaptrConfig, points: int):
        super().__init__()
        d = cfg.d_model
        self.self_attn = nn.MultiheadAttention(d, cfg.num_heads, batch_first=True)
        self.norm1 = nn.LayerNorm(d)
        self.cross_attn = Pseudo3DAttn(d, cfg.num_heads, cfg.num_levels, points, 2,
                                       cfg.view_selection)
        self.norm2 = nn.LayerNorm(d)
        self.linear1 = nn.Linear(d, cfg.ffn_dim)
        self.linear2 = nn.Linear(cfg.ffn_dim, d)
        self.norm3 = nn.LayerNorm(d)

    def forward(self, tgt, pos, ref, memories, view_shapes, sample_of_query=None):
        q = tgt + pos
        tgt = self.norm1(tgt + self.self_attn(q, q, tgt, need_weights=False)[0])
        values = self.cross_attn.project_values(memories)
        a, mask_logits = self.cross_attn(tgt + pos, ref, values, view_shapes, (HOR_AXES, VER_AXES),
                                  sample_of_query)
        tgt = self.norm2(tgt + a)
        tgt = self.norm3(tgt + self.linear2(F.relu(self.linear1(tgt))))
        return tgt, mask_logits


class PoseDecoder(nn.Module):
    def __init__(self, cfg: RaptrConfig):
        super().__init__()
        d, K = cfg.d_model, cfg.num_joints
        self.query_embed = nn.Embedding(cfg.num_queries, 2 * d)
        self.ref_pose_head = nn.Linear(d, 3 * K)
        self.pose_head = MLP(d, d, 3 * K, 3)
        self.class_head = nn.Linear(d, 1)
        self.layers = nn.ModuleList(DecoderLayer(cfg, K) for _ in range(cfg.pose_layers))

    def forward(self, memories, view_shapes, out):
        """-> (joints `[B, N, K, 3]`, score logits `[B, N]`)."""
        B, d = memories[0].shape[0], self.ref_pose_head.in_features
        N, K = self.query_embed.num_embeddings, self.ref_pose_head.out_features // 3
        # Expanding to the batch before slicing keeps torch.onnx's constant folding off the
        # parameter, so `query_embed.weight` keeps its name in ONNX exports.
        qe = self.query_embed.weight[None].expand(B, -1, -1)
        qpos, tgt = qe[..., :d], qe[..., d:]
        ref = torch.sigmoid(self.ref_pose_head(qpos)).view(B, N, K, 3)
        out["pose.ref0"] = ref
        score = None
        for l, layer in enumerate(self.layers):
            tgt, mask_logits = layer(tgt, qpos, ref, memories, view_shapes)
            ref = torch.sigmoid(inverse_sigmoid(ref) + self.pose_head(tgt).view(B, N, K, 3))
            score = self.class_head(tgt)[..., 0]
            out[f"pose.{l}.ref"], out[f"pose.{l}.score"] = ref, score
            if mask_logits is not None:
                out[f"pose.{l}.mask_logits"] = mask_logits
        return ref, score


class JointDecoder(nn.Module):
    def __init__(self, cfg: RaptrConfig):
        super().__init__()
        d = cfg.d_model
        self.query_embed = nn.Embedding(cfg.num_joints, 2 * d)
        self.joint_head = MLP(d, d, 3, 3)
        self.layers = nn.ModuleList(DecoderLayer(cfg, cfg.joint_points)
                                    for _ in range(cfg.joint_layers))

    def forward(self, poses, memories, view_shapes, out):
        """Refines every pose `[B, N, K, 3]` with K joint queries each."""
        B, N, K, _ = poses.shape
        d = self.joint_head.layers[0].in_features
        qe = self.query_embed.weight[None].expand(B * N, -1, -1)
        jpos, jtgt = qe[..., :d], qe[..., d:]
        sample_of_query = torch.arange(B, device=poses.device).repeat_interleave(N)
        jref = poses.reshape(B * N, K, 1, 3)
        for l, layer in enumerate(self.layers):
            jtgt, mask_logits = layer(jtgt, jpos, jref, memories, view_shapes, sample_of_query)
            jref = torch.sigmoid(inverse_sigmoid(jref) + self.joint_head(jtgt)[:, :, None])
            out[f"joint.{l}.joints"] = jref.view(B, N, K, 3)
            if mask_logits is not None:
                out[f"joint.{l}.mask_logits"] = mask_logits.view(B, N, K, -1, 2)
        return jref.view(B, N, K, 3)


class InputProj(nn.Sequential):
    def __init__(self, cin: int, d: int):
        super().__init__(nn.Conv2d(cin, d, 1), nn.GroupNorm(32, d, eps=1e-5))


class Raptr(nn.Module):
    """The whole model: heatmaps in, normalised joints and scores out."""

    def __init__(self, cfg: RaptrConfig):
        super().__init__()
        if cfg.hor_shape[0] != cfg.ver_shape[0]:
            raise ValueError("hor_shape and ver_shape must have the same depth rows")
        if cfg.num_levels != 3:
            raise ValueError("num_levels must be 3 (C3, C4, C5)")
        self.cfg = cfg
        w, d = cfg.backbone_width, cfg.d_model
        self.backbone = Backbone(cfg)
        self.input_proj = nn.ModuleList(InputProj(c, d) for c in (2 * w, 4 * w, 8 * w))
        self.level_embed = nn.Parameter(torch.zeros(cfg.num_levels, d))
        self.encoder = Encoder(cfg)
        self.pose_decoder = PoseDecoder(cfg)
        self.joint_decoder = JointDecoder(cfg)

    def forward(self, hor, ver):
        """Preprocessed heatmaps `[B, T, D, W]`, `[B, T, D, H]` -> (joints `[B, N, K, 3]`
        normalised, scores `[B, N]` in [0, 1])."""
        st = self.stages(hor, ver)
        return st["joints"], st["scores"]

    def stages(self, hor, ver):
        """Every intermediate result, by the names the golden fixtures use."""
        cfg, out = self.cfg, {}
        B, d = hor.shape[0], cfg.d_model
        dtype, dev = hor.dtype, hor.device
        # Expanded to the batch first, so that ONNX constant folding keeps `level_embed` by name.
        level_embed = self.level_embed[None].expand(B, -1, -1)
        tokens, pos, refs, shapes = {}, {}, {}, {}
        for view, x in (("hor", hor), ("ver", ver)):
            levels = self.backbone(x)
            xs, ps, rs, sh = [], [], [], []
            for s, c in enumerate(levels):
                out[f"backbone.{view}.{s}"] = c
                p = self.input_proj[s](c)
                out[f"proj.{view}.{s}"] = p
                rows, cols = p.shape[-2:]
                sh.append((rows, cols))
                xs.append(p.flatten(2).transpose(1, 2))
                ps.append(sine_position(rows, cols, d, dtype, dev)[None] + level_embed[:, s:s + 1])
                rs.append(token_reference_points(rows, cols, dtype, dev))
            tokens[view] = torch.cat(xs, 1)
            pos[view] = torch.cat(ps, 1)
            refs[view] = torch.cat(rs, 0)[None].expand(B, -1, -1)
            shapes[view] = sh
            out[f"pos.{view}"] = pos[view][0]
        memories = self.encoder(tokens["hor"], tokens["ver"], pos, refs, shapes, out)
        view_shapes = (shapes["hor"], shapes["ver"])
        ref, score = self.pose_decoder(memories, view_shapes, out)
        out["initial_joints"] = ref
        out["scores"] = torch.sigmoid(score)
        out["joints"] = self.joint_decoder(ref, memories, view_shapes, out)
        return out
