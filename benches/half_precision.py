"""How far half-precision weight files move the world joints, per preset (random weights) or
for a trained weight file.

    python benches/half_precision.py [--presets mmvr hiber] [--keep-f32 REGEX]
    python benches/half_precision.py --weights weights/bundled/model.safetensors --inputs S/*.npz

For each preset: random weights (seed 0) exported by weights/export.py as f32, f16 and bf16
(and, with --keep-f32, bf16/f16 files keeping the matching tensors in f32), each run by the
release `raptr-infer` at threshold 0 on one input (mmvr: the bundled MMVR frame; hiber: a seeded
random HIBER-shaped input), and the largest world-joint difference to the f32 file printed: over
all queries, and over the people the f32 file reports (score >= 0.5). With --weights, that file's
weights instead of a preset's, on --inputs (default: the bundled MMVR frame). Needs torch (for the
export) and a built `target/release/raptr-infer`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "weights"))

from export import random_init, save_safetensors  # noqa: E402
from raptr_ref import Raptr, preset  # noqa: E402

BINARY = ROOT / "target" / "release" / "raptr-infer"


def world_joints(weights: Path, sample: Path) -> tuple[np.ndarray, np.ndarray]:
    """(joints `[N, K, 3]`, scores `[N]`) of every query of the sample, in query order."""
    out = subprocess.run([str(BINARY), str(sample), "--weights", str(weights), "--threshold", "0",
                          "-q", "-o", "-"], check=True, capture_output=True, text=True).stdout
    report = json.loads(out)
    poses = sorted(report["samples"][0]["poses"], key=lambda p: p["query"])
    return (np.array([[j["world"] for j in p["joints"]] for p in poses]),
            np.array([p["score"] for p in poses]))


def trained(path: Path) -> Raptr:
    """The model of a raptr safetensors file (f32, f16 or bf16 tensors)."""
    from safetensors import safe_open
    from raptr_ref import RaptrConfig
    with safe_open(str(path), "pt") as f:
        cfg = RaptrConfig.from_json_dict(json.loads(f.metadata()["raptr_config"]))
        state = {k: f.get_tensor(k).float() for k in f.keys()}
    model = Raptr(cfg).eval()
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.endswith("num_batches_tracked") for k in missing):
        raise SystemExit(f"{path}: missing {missing}, unexpected {unexpected}")
    return model


def compare(name: str, model: Raptr, samples: list[Path], tmp: Path, keep_f32) -> None:
    files = {}
    for dtype in ["f32", "f16", "bf16"]:
        files[dtype] = tmp / f"{name}-{dtype}.safetensors"
        save_safetensors(model, files[dtype], dtype)
        if keep_f32 and dtype != "f32":
            files[f"{dtype}+f32"] = tmp / f"{name}-{dtype}-mixed.safetensors"
            save_safetensors(model, files[f"{dtype}+f32"], dtype, keep_f32)
    references = [world_joints(files["f32"], s) for s in samples]
    for label, path in files.items():
        if label == "f32":
            continue
        every, reported, people = 0.0, 0.0, 0
        for sample, (joints, scores) in zip(samples, references):
            moved = np.abs(world_joints(path, sample)[0] - joints).max(axis=(1, 2))
            every = max(every, moved.max())
            keep = scores >= 0.5
            people += int(keep.sum())
            if keep.any():
                reported = max(reported, moved[keep].max())
        print(f"{name} {label}: world joints move by at most {every * 100:.2f} cm over all queries, "
              f"{reported * 100:.2f} cm over the {people} reported people of {len(samples)} inputs")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["mmvr", "hiber"])
    p.add_argument("--keep-f32", metavar="REGEX")
    p.add_argument("--weights", type=Path, help="a trained raptr safetensors file instead of presets")
    p.add_argument("--inputs", nargs="+", type=Path, help="inputs for --weights")
    args = p.parse_args()
    bundled = ROOT / "weights" / "bundled" / "sample-mmvr-00383.npz"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.weights:
            compare(args.weights.stem, trained(args.weights), args.inputs or [bundled], tmp,
                    args.keep_f32)
            return
        for name in args.presets:
            cfg = preset(name)
            model = Raptr(cfg).eval()
            random_init(model, 0)
            if name == "hiber":
                rng = np.random.default_rng(0)
                sample = tmp / "hiber.npz"
                shape = (cfg.num_frames, *cfg.hor_shape)
                np.savez(sample, hor=rng.random(shape, dtype=np.float32),
                         ver=rng.random((cfg.num_frames, *cfg.ver_shape), dtype=np.float32))
            else:
                sample = bundled
            compare(name, model, [sample], tmp, args.keep_f32)

if __name__ == "__main__":
    main()
