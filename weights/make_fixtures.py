"""Regenerate every golden fixture under `weights/fixtures/` from nothing.

    python weights/make_fixtures.py

For each fixture preset (`tiny`: small non-square maps with K=5; `mmvr-small`: 64 x 32 maps shaped
like MMVR's, K=17, two layers everywhere, log preprocessing and NaN in the input) it writes:

- `model.safetensors` (f32): seeded random weights (`export.random_init`) with the config in the
  header (the Rust tests derive the f16 and bf16 files from it);
- `model.onnx` and `model-folded.onnx` (tiny only, to keep the fixtures small): the whole forward
  pass, with parameter names preserved, and as torch's constant-folded eval-mode export;
- `golden.npz`: raw inputs and every stage of the reference forward pass, computed in float64 from
  the f32 weights: backbone levels, projected levels, positions, encoder memory after each layer,
  pose-decoder references, scores and view-mask logits after each layer, joint-decoder joints after
  each layer, and the final joints in radar, world and image coordinates.

The script checks what the fixtures must exercise (all four view-mask patterns, sampling points
outside the maps, no mask logit or score within a hair of its threshold) and fails otherwise.
Rerunning it reproduces the committed values (within 1e-6; the arithmetic is deterministic).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from export import random_init, save_onnx, save_safetensors  # noqa: E402
from raptr_ref import Raptr, preprocess, preset  # noqa: E402
from calibration import Calibration  # noqa: E402

# preset -> (seed, whether to commit an ONNX export). f16/bf16 files are made by the tests.
FIXTURES = {"tiny": (1, True), "mmvr-small": (3, False)}
BATCH = 2
MARGIN = 1e-4


def make_inputs(cfg, seed: int):
    """Raw heatmaps: standard normal for identity preprocessing, positive power with NaN and inf
    for log preprocessing (as in real MMVR maps)."""
    g = torch.Generator().manual_seed(1000 + seed)
    hor = torch.randn(BATCH, cfg.num_frames, *cfg.hor_shape, generator=g, dtype=torch.float64)
    ver = torch.randn(BATCH, cfg.num_frames, *cfg.ver_shape, generator=g, dtype=torch.float64)
    if cfg.preprocess["hor"]["log"]:
        hor = torch.exp(hor * 0.5 + 1.0)
        ver = torch.exp(ver * 0.5 + 0.7)
        ver[:, :, -2:, :5] = float("nan")
        hor[0, 1, 3, 4] = float("inf")
    return hor.float(), ver.float()


def check_coverage(name: str, stages: dict) -> None:
    """Fail unless the fixture exercises every mask pattern, with margins from the thresholds."""
    logits = [v for k, v in stages.items() if k.endswith("mask_logits")]
    if logits:
        patterns = set()
        for lg in logits:
            keep = (lg > 0).reshape(-1, 2)
            patterns |= {tuple(int(b) for b in row) for row in keep.tolist()}
            closest = lg.abs().min().item()
            if closest < MARGIN:
                raise SystemExit(f"{name}: a view-mask logit is {closest:.2e} from 0; reseed")
        if patterns != {(0, 0), (0, 1), (1, 0), (1, 1)}:
            raise SystemExit(f"{name}: mask patterns {sorted(patterns)} miss some of the four")
    margin = (stages["scores"] - 0.5).abs().min().item()
    if margin < MARGIN:
        raise SystemExit(f"{name}: a score is {margin:.2e} from 0.5; reseed")


def outside_fraction(model: Raptr, stages: dict) -> float:
    """Share of encoder sampling points that fall outside [0, 1]^2 (must be > 0)."""
    layer = model.encoder.layers[0].cross_attn
    cfg = model.cfg
    q = stages["proj.hor.0"].flatten(2).transpose(1, 2)
    off = layer.sampling_offsets(q).view(q.shape[0], q.shape[1], cfg.num_heads, cfg.num_levels,
                                         cfg.enc_points, 2)
    rows, cols = stages["proj.ver.0"].shape[-2:]
    loc = 0.5 + off / torch.tensor([cols, rows], dtype=off.dtype)
    return ((loc < 0) | (loc > 1)).any(-1).double().mean().item()


def main() -> None:
    calib = Calibration.load(HERE / "fixtures" / "calib.json")
    for name, (seed, with_onnx) in FIXTURES.items():
        cfg = preset(name)
        out = HERE / "fixtures" / name
        out.mkdir(parents=True, exist_ok=True)
        model = Raptr(cfg).eval()
        random_init(model, seed)
        with torch.no_grad():
            # Weights are rounded to f32 first: the f32 file is the model.
            model.float()
            save_safetensors(model, out / "model.safetensors", "f32")
            if with_onnx:
                save_onnx(model, out / "model.onnx")
                save_onnx(model, out / "model-folded.onnx", folded=True)
            hor, ver = make_inputs(cfg, seed)
            model.double()
            hor64 = preprocess(hor.double(), cfg.preprocess["hor"])
            ver64 = preprocess(ver.double(), cfg.preprocess["ver"])
            stages = model.stages(hor64, ver64)
            check_coverage(name, stages)
            frac = outside_fraction(model, stages)
            if frac <= 0:
                raise SystemExit(f"{name}: no encoder sampling point falls outside the maps")
            radar = calib.to_metric(stages["joints"])
            stages["radar_joints"] = radar
            stages["world_joints"] = calib.to_world(radar)
            stages["image_joints"] = calib.to_image(radar)
            stages["initial_radar_joints"] = calib.to_metric(stages["initial_joints"])
        arrays = {"input.hor": hor.numpy(), "input.ver": ver.numpy(),
                  "pre.hor": hor64.numpy(), "pre.ver": ver64.numpy()}
        arrays.update({k: v.detach().numpy() for k, v in stages.items()})
        np.savez_compressed(out / "golden.npz", **arrays)
        print(f"{name}: {len(arrays)} arrays, encoder points outside the maps: {frac:.0%}")


if __name__ == "__main__":
    main()
