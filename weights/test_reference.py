"""Tests of the PyTorch reference itself (run by hand: `python -m pytest weights/`)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from export import random_init, save_onnx  # noqa: E402
from raptr_ref import (HOR_AXES, VER_AXES, Raptr, apply_view_mask, preset,  # noqa: E402
                       pseudo3d_attn_core)


def bilinear_loop(img, x, y):
    """The contract's bilinear rule, one point at a time: img `[C, rows, cols]`."""
    _, rows, cols = img.shape
    px, py = x * cols - 0.5, y * rows - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    wx, wy = px - x0, py - y0
    acc = torch.zeros(img.shape[0], dtype=img.dtype)
    for dx, dy, w in ((0, 0, (1 - wx) * (1 - wy)), (1, 0, wx * (1 - wy)),
                      (0, 1, (1 - wx) * wy), (1, 1, wx * wy)):
        cx, cy = x0 + dx, y0 + dy
        if 0 <= cx < cols and 0 <= cy < rows:
            acc += w * img[:, cy, cx]
    return acc


def pseudo3d_loop(values, view_shapes, view_axes, loc, weights):
    B, Q, M, S, P, _ = loc.shape
    Dh = values[0].shape[-1]
    out = torch.zeros(B, Q, M * Dh, dtype=loc.dtype)
    for b in range(B):
        for q in range(Q):
            for m in range(M):
                for v, (value, shapes, (ac, ar)) in enumerate(zip(values, view_shapes, view_axes)):
                    start = 0
                    for s, (rows, cols) in enumerate(shapes):
                        img = value[b, start:start + rows * cols, m].T.reshape(Dh, rows, cols)
                        start += rows * cols
                        for p in range(P):
                            x, y = loc[b, q, m, s, p, ac].item(), loc[b, q, m, s, p, ar].item()
                            out[b, q, m * Dh:(m + 1) * Dh] += (
                                weights[b, q, m, s, p, v] * bilinear_loop(img, x, y))
    return out


@pytest.mark.parametrize("views", [1, 2, 3])
def test_pseudo3d_core_matches_loop(views):
    g = torch.Generator().manual_seed(views)
    B, Q, M, S, P, Dh = 2, 3, 2, 2, 4, 3
    all_shapes = [[(4, 5), (2, 3)], [(4, 3), (2, 2)], [(1, 1), (3, 1)]]
    all_axes = [HOR_AXES, VER_AXES, (0, 1)]
    shapes, axes = all_shapes[:views], all_axes[:views]
    values = [torch.randn(B, sum(r * c for r, c in sh), M, Dh, generator=g, dtype=torch.float64)
              for sh in shapes]
    loc = torch.rand(B, Q, M, S, P, 3, generator=g, dtype=torch.float64) * 1.6 - 0.3
    # Exact pixel centres, the borders of the map and points far outside.
    loc[0, 0, 0, 0, 0] = torch.tensor([0.5 / 5, 0.5 / 3, 0.5 / 4], dtype=torch.float64)
    loc[0, 0, 0, 0, 1] = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    loc[0, 0, 0, 0, 2] = torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
    loc[0, 0, 0, 0, 3] = torch.tensor([-2.0, 3.0, 0.5], dtype=torch.float64)
    w = torch.rand(B, Q, M, S, P, views, generator=g, dtype=torch.float64)
    got = pseudo3d_attn_core(values, shapes, axes, loc, w)
    want = pseudo3d_loop(values, shapes, axes, loc, w)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_view_mask_keeps_each_head_normalised():
    g = torch.Generator().manual_seed(0)
    B, Q, M, S, P, V = 2, 5, 3, 2, 4, 2
    a = torch.randn(B, Q, M, S * P * V, generator=g, dtype=torch.float64).softmax(-1)
    a = a.view(B, Q, M, S, P, V)
    keep = torch.rand(B, Q, P, V, generator=g) > 0.4
    keep[0, 0] = False  # every entry dropped: the head outputs zero
    keep[0, 1] = torch.tensor([[True, False], [False, True], [False, False], [True, True]])
    out = apply_view_mask(a, keep)
    sums = out.sum(dim=(3, 4, 5))
    expect = torch.where(keep.flatten(2).any(-1)[..., None], 1.0, 0.0).expand_as(sums)
    torch.testing.assert_close(sums, expect.to(sums.dtype))
    assert torch.all(out[~keep[:, :, None, None].expand_as(out)] == 0)
    # [1,0] moves the vertical weight onto the horizontal one (plus the pooled share).
    k = keep[0, 1]
    pool = a[0, 1, :, :, 2].sum(dim=(1, 2))  # point 2 is [0,0]
    share = pool / (k.sum() * S)  # spread over every kept entry of the head, all levels
    torch.testing.assert_close(out[0, 1, :, :, 0, 0], a[0, 1, :, :, 0].sum(-1) + share[:, None])
    torch.testing.assert_close(out[0, 1, :, :, 3], a[0, 1, :, :, 3] + share[:, None, None])


def test_forward_is_deterministic():
    cfg = preset("tiny")
    model = Raptr(cfg).eval()
    random_init(model, 3)
    hor = torch.randn(1, cfg.num_frames, *cfg.hor_shape)
    ver = torch.randn(1, cfg.num_frames, *cfg.ver_shape)
    with torch.no_grad():
        a = model(hor, ver)
        b = model(hor, ver)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("name", ["tiny", "mmvr-small"])
def test_onnx_runtime_matches_pytorch(tmp_path, name):
    ort = pytest.importorskip("onnxruntime")
    cfg = preset(name)
    model = Raptr(cfg).eval()
    random_init(model, 5)
    save_onnx(model, tmp_path / "m.onnx", batch=1, style="torchscript")  # batch 2 below
    hor = torch.randn(2, cfg.num_frames, *cfg.hor_shape)
    ver = torch.randn(2, cfg.num_frames, *cfg.ver_shape)
    with torch.no_grad():
        joints, scores = model(hor, ver)
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    got_j, got_s = sess.run(["joints", "scores"], {"hor": hor.numpy(), "ver": ver.numpy()})
    np.testing.assert_allclose(got_j, joints.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(got_s, scores.numpy(), atol=1e-4, rtol=0)
