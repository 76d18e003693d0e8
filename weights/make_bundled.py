"""Regenerate the bundled demo files under `weights/bundled/` (all but the model).

    python weights/make_bundled.py

- `model.safetensors` is not written here: it is the `mmvr-demo` preset trained on synthetic
  scenes by `weights/train.py` (its docstring and README.md, "The bundled demo model", give the
  commands). `--random-model` writes the preset with seeded random weights instead.
- `../presets/<name>.json`: the config of every preset, for the Rust benchmarks.
- `sample-mmvr-00383.npz`: frame 00383 of MMVR (Rahman et al., ECCV 2024, Zenodo 12611978;
  credit the dataset and follow its license), keys `hm_hori` and `hm_vert`, each `[4, 256, 128]`
  float32: the one real frame repeated 4 times (as RETR pads the first frames of a segment).
- `sample-mmvr-00383.f32`: the same frame as raw little-endian float32, the horizontal view
  `[256, 128]` then the vertical `[256, 128]`, for the C example (`examples/c/`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from export import random_init, save_safetensors  # noqa: E402
from raptr_ref import Raptr, preset  # noqa: E402

PRESETS = ["tiny", "mmvr-small", "mmvr-demo", "mmvr", "hiber"]

SAMPLE = HERE / "fixtures" / "mmvr-sample" / "00383_radar.npz"


def main() -> None:
    out = HERE / "bundled"
    out.mkdir(exist_ok=True)
    if "--random-model" in sys.argv[1:]:
        model = Raptr(preset("mmvr-demo")).eval()
        random_init(model, 0)
        save_safetensors(model, out / "model.safetensors")
    radar = np.load(SAMPLE)
    frames = {k: np.repeat(radar[k][None].astype(np.float32), 4, axis=0) for k in ("hm_hori", "hm_vert")}
    np.savez_compressed(out / "sample-mmvr-00383.npz", **frames)
    raw = np.concatenate([radar[k].astype("<f4").ravel() for k in ("hm_hori", "hm_vert")])
    raw.tofile(out / "sample-mmvr-00383.f32")
    presets = HERE / "presets"
    presets.mkdir(exist_ok=True)
    for name in PRESETS:
        (presets / f"{name}.json").write_text(json.dumps(preset(name).to_json_dict(), indent=1) + "\n")
    print(f"wrote {out} and {presets}")


if __name__ == "__main__":
    main()
