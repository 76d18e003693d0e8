"""Regenerate every golden fixture under `weights/fixtures/` from nothing.

    python weights/make_fixtures.py [--only hiber-layout]     # under torch 2.15
    python weights/make_fixtures.py --only onnx-torch          # once under torch 2.15, once 2.16

For each fixture preset (`tiny`: small non-square maps with K=5; `mmvr-small`: 64 x 32 maps shaped
like MMVR's, K=17, two layers everywhere, log preprocessing and NaN in the input) it writes:

- `model.safetensors` (f32): seeded random weights (`export.random_init`) with the config in the
  header (the Rust tests derive the f16 and bf16 files from it);
- `golden.npz`: raw inputs and every stage of the reference forward pass, computed in float64 from
  the f32 weights: backbone levels, projected levels, positions, encoder memory after each layer,
  pose-decoder references, scores and view-mask logits after each layer, joint-decoder joints after
  each layer, and the final joints in radar, world and image coordinates.

`weights/fixtures/hiber-layout/model.safetensors`: the `tiny` preset with HIBER's 14 joints (seed
4), for evaluations of HIBER's layout (the Python package's distributed tests build the dataset);

and in `weights/fixtures/onnx/`, for the ONNX import (`tests/onnx.rs`), the `micro` preset's
`model.safetensors` and its exports by both references (`raptr_ref.Raptr` and the differently
written `raptr_ref_alt.RaptrAlt`, same weights), gzipped (`NAME.onnx.gz`, external data in
`NAME.onnx.data.gz`): see `ONNX_FIXTURES`. TorchScript's `training=PRESERVE` export of the eval-mode
model is checked to be byte-identical to its `EVAL` export, so the latter stands for both.
`--only onnx-torch` adds the exports whose folds depend on the torch that made them (see
`TORCH_EXPORTS`: a third reference, `raptr_ref_variant.RaptrVariant`, in every style, and both
references at MMVR's map size), each verified through ONNX Runtime, with PyTorch's outputs beside
them; run it under each torch of `TORCHES` (a virtual environment per torch: `pip install
torch==2.16.0 torchvision onnx onnxscript onnxruntime safetensors numpy`).

The script checks what the fixtures must exercise (all four view-mask patterns, sampling points
outside the maps, no mask logit or score within a hair of its threshold) and fails otherwise.
Rerunning it reproduces the committed values (within 1e-6; the arithmetic is deterministic).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from export import random_init, save_onnx, save_safetensors  # noqa: E402
from raptr_ref import Raptr, preprocess, preset  # noqa: E402
from raptr_ref_alt import RaptrAlt  # noqa: E402
from raptr_ref_variant import RaptrVariant  # noqa: E402
from calibration import Calibration  # noqa: E402

# preset -> seed. f16/bf16 files are made by the tests.
FIXTURES = {"tiny": 1, "mmvr-small": 3}

# The ONNX exports of the micro preset: file name -> (reference, style, options of save_onnx).
ONNX_FIXTURES = {
    "ref-dynamo": ("ref", "dynamo", {"external_data": True}),  # torch's defaults
    "ref-dynamo-unoptimized": ("ref", "dynamo-unoptimized", {"external_data": False}),
    "ref-torchscript": ("ref", "torchscript", {}),
    "ref-torchscript-folded": ("ref", "torchscript-folded", {}),
    "ref-torchscript-f16": ("ref", "torchscript", {"half": True}),
    "ref-dynamo-f16": ("ref", "dynamo", {"half": True, "external_data": False}),
    "alt-dynamo": ("alt", "dynamo", {"external_data": False}),
    "alt-torchscript-folded": ("alt", "torchscript-folded", {}),
}
ONNX_SEED = 2

# Exports that depend on the torch that makes them, written by each torch in `TORCHES`
# (`--only onnx-torch`, run once under each): stem -> (reference, style, batch, preset). The
# `micro-wide` preset is `micro` with MMVR's 256 x 128 maps (the same weights), where torch's
# optimiser folds the positions level by level instead of whole. File names end in the torch's
# version: `variant-dynamo-torch2.16.onnx.gz`; `torch2.16.outputs.npz` holds each export's inputs
# and PyTorch's outputs (`STEM.hor`, `STEM.ver`, `STEM.joints`, `STEM.scores`).
TORCHES = ("2.15", "2.16")
TORCH_EXPORTS = {
    "variant-dynamo": ("variant", "dynamo", 2, "micro"),
    "variant-dynamo-unoptimized": ("variant", "dynamo-unoptimized", 2, "micro"),
    "variant-torchscript": ("variant", "torchscript", 2, "micro"),
    "variant-torchscript-folded": ("variant", "torchscript-folded", 2, "micro"),
    "ref-dynamo-wide": ("ref", "dynamo", 1, "micro-wide"),
}
HIBER_LAYOUT_SEED = 4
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


def seeded_model(cfg, seed: int) -> Raptr:
    """`raptr_ref.Raptr` of `cfg` in eval mode with `export.random_init`'s weights for `seed`,
    rounded to f32 (the f32 file is the model)."""
    model = Raptr(cfg).eval()
    random_init(model, seed)
    return model.float()


def make_hiber_layout_model(out: Path) -> None:
    """The `tiny` preset with HIBER's 14 joints, seeded random weights (f32)."""
    from dataclasses import replace

    from raptr_ref import HIBER14

    cfg = replace(preset("tiny"), num_joints=14, joint_names=list(HIBER14))
    out.mkdir(parents=True, exist_ok=True)
    model = seeded_model(cfg, HIBER_LAYOUT_SEED)
    with torch.no_grad():
        save_safetensors(model, out / "model.safetensors", "f32")
    print(f"hiber-layout: {out / 'model.safetensors'}")


def main() -> None:
    if sys.argv[1:] == ["--only", "hiber-layout"]:
        make_hiber_layout_model(HERE / "fixtures" / "hiber-layout")
        return
    if sys.argv[1:] == ["--only", "onnx-torch"]:
        make_torch_exports(HERE / "fixtures" / "onnx")
        return
    calib = Calibration.load(HERE / "fixtures" / "calib.json")
    for name, seed in FIXTURES.items():
        cfg = preset(name)
        out = HERE / "fixtures" / name
        out.mkdir(parents=True, exist_ok=True)
        model = seeded_model(cfg, seed)
        with torch.no_grad():
            save_safetensors(model, out / "model.safetensors", "f32")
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
    make_hiber_layout_model(HERE / "fixtures" / "hiber-layout")
    make_onnx_fixtures(HERE / "fixtures" / "onnx")


def gzip_file(path: Path) -> None:
    """`path` -> `path.gz` (no timestamp: reruns give the same bytes), removing `path`."""
    import gzip

    with open(path, "rb") as src, open(f"{path}.gz", "wb") as raw:
        with gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=9, mtime=0, filename="") as dst:
            dst.write(src.read())
    path.unlink()


def make_onnx_fixtures(out: Path) -> None:
    """The micro preset's safetensors file and `ONNX_FIXTURES`, after checking that both
    references compute the same outputs from the same weights."""
    import tempfile

    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.gz"):
        if "-torch" not in old.name:  # those of `make_torch_exports`
            old.unlink()
    ref, alt = micro_model("ref", False), micro_model("alt", False)
    save_safetensors(ref, out / "model.safetensors", "f32")
    hor, ver = make_inputs(ref.cfg, ONNX_SEED)
    with torch.no_grad():
        (j_ref, s_ref), (j_alt, s_alt) = ref(hor, ver), alt(hor, ver)
    gap = max((j_ref - j_alt).abs().max().item(), (s_ref - s_alt).abs().max().item())
    if gap > 1e-5:
        raise SystemExit(f"raptr_ref_alt differs from raptr_ref by {gap:.2e}")
    models = {"ref": ref, "alt": alt}
    for name, (which, style, options) in ONNX_FIXTURES.items():
        path = out / f"{name}.onnx"
        save_onnx(models[which], path, style=style, **options)
        models[which].float()
        gzip_file(path)
        if Path(f"{path}.data").exists():
            gzip_file(Path(f"{path}.data"))
    with tempfile.TemporaryDirectory() as tmp:
        eval_, preserve = Path(tmp) / "eval.onnx", Path(tmp) / "preserve.onnx"
        save_onnx(ref, eval_, style="torchscript")
        save_onnx(ref, preserve, style="torchscript-preserve")
        if eval_.read_bytes() != preserve.read_bytes():
            raise SystemExit("the PRESERVE export differs from the EVAL one: commit it as well")
    print(f"onnx: micro preset, {len(ONNX_FIXTURES)} exports; references agree to {gap:.1e}")


def torch_version() -> str:
    """The running torch's `major.minor`, which must be one of `TORCHES`."""
    version = ".".join(torch.__version__.split("+")[0].split(".")[:2])
    if version not in TORCHES:
        raise SystemExit(f"torch {torch.__version__}: the fixtures are made by torch {TORCHES}")
    return version


def micro_model(kind: str, wide: bool) -> Raptr:
    """The micro preset's seeded model (`ONNX_SEED`) as reference `kind`; `wide`: MMVR's maps."""
    from dataclasses import replace

    cfg = preset("micro")
    if wide:
        cfg = replace(cfg, hor_shape=[256, 128], ver_shape=[256, 128])
    ref = seeded_model(cfg, ONNX_SEED)
    if kind == "ref":
        return ref
    model = {"alt": RaptrAlt, "variant": RaptrVariant}[kind](cfg).eval()
    model.load_state_dict(ref.state_dict(), strict=True)
    return model


def make_torch_exports(out: Path) -> None:
    """`TORCH_EXPORTS` by the running torch, each verified through ONNX Runtime, with the
    outputs PyTorch gives on their inputs; the variant checked against `raptr_ref` first."""
    version = torch_version()
    arrays = {}
    for stem, (kind, style, batch, name) in TORCH_EXPORTS.items():
        model = micro_model(kind, name == "micro-wide")
        hor, ver = (x[:batch] for x in make_inputs(model.cfg, ONNX_SEED))
        if name == "micro-wide":
            # Blocks of 8 x 8 cells in eighths: stored beside the exports, they compress.
            hor, ver = ((x[..., ::8, ::8] * 8).round().repeat_interleave(8, -2)
                        .repeat_interleave(8, -1) / 8 for x in (hor, ver))
        with torch.no_grad():
            joints, scores = model(hor, ver)
            if kind != "ref":
                want, _ = micro_model("ref", name == "micro-wide")(hor, ver)
                gap = (joints - want).abs().max().item()
                if gap > 1e-5:
                    raise SystemExit(f"{stem}: {kind} differs from raptr_ref by {gap:.2e}")
        path = out / f"{stem}-torch{version}.onnx"
        save_onnx(model, path, batch=batch, style=style)
        gzip_file(path)
        if Path(f"{path}.data").exists():
            gzip_file(Path(f"{path}.data"))
        arrays.update({f"{stem}.hor": hor.numpy(), f"{stem}.ver": ver.numpy(),
                       f"{stem}.joints": joints.numpy(), f"{stem}.scores": scores.numpy()})
    np.savez_compressed(out / f"torch{version}.outputs.npz", **arrays)
    print(f"onnx: {len(TORCH_EXPORTS)} exports by torch {torch.__version__}")


if __name__ == "__main__":
    main()
