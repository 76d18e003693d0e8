"""How far half-precision weight files move the world joints, per preset (random weights).

    python benches/half_precision.py [--presets mmvr hiber] [--keep-f32 REGEX]

For each preset: random weights (seed 0) exported by weights/export.py as f32, f16 and bf16
(and, with --keep-f32, bf16/f16 files keeping the matching tensors in f32), each run by the
release `raptr-infer` at threshold 0 on one input (mmvr: the bundled MMVR frame; hiber: a seeded
random HIBER-shaped input), and the largest world-joint difference to the f32 file printed. Needs
torch (for the export) and a built `target/release/raptr-infer`.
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


def world_joints(weights: Path, sample: Path) -> np.ndarray:
    out = subprocess.run([str(BINARY), str(sample), "--weights", str(weights), "--threshold", "0",
                          "-q", "-o", "-"], check=True, capture_output=True, text=True).stdout
    report = json.loads(out)
    poses = sorted(report["samples"][0]["poses"], key=lambda p: p["query"])
    return np.array([[j["world"] for j in p["joints"]] for p in poses])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["mmvr", "hiber"])
    p.add_argument("--keep-f32", metavar="REGEX")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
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
                sample = ROOT / "weights" / "bundled" / "sample-mmvr-00383.npz"
            files = {}
            for dtype in ["f32", "f16", "bf16"]:
                files[dtype] = tmp / f"{name}-{dtype}.safetensors"
                save_safetensors(model, files[dtype], dtype)
                if args.keep_f32 and dtype != "f32":
                    files[f"{dtype}+f32"] = tmp / f"{name}-{dtype}-mixed.safetensors"
                    save_safetensors(model, files[f"{dtype}+f32"], dtype, args.keep_f32)
            reference = world_joints(files["f32"], sample)
            for label, path in files.items():
                if label == "f32":
                    continue
                err = np.abs(world_joints(path, sample) - reference).max()
                print(f"{name} {label}: world joints move by at most {err * 100:.2f} cm")


if __name__ == "__main__":
    main()
