"""Print the markdown table of every tensor name and shape per preset (for weights/README.md).

    python weights/list_tensors.py

Layer indices are folded into `{i}` (encoder), `{l}` (decoders); the layer counts are in the
config table above the generated one.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from raptr_ref import Raptr, preset  # noqa: E402

PRESETS = ["tiny", "mmvr-small", "mmvr", "hiber"]


def folded(name: str) -> str:
    name = re.sub(r"^encoder\.layers\.\d+", "encoder.layers.{i}", name)
    return re.sub(r"^(pose|joint)_decoder\.layers\.\d+", r"\1_decoder.layers.{l}", name)


def main() -> None:
    shapes: dict[str, dict[str, str]] = {}
    for p in PRESETS:
        for k, v in Raptr(preset(p)).state_dict().items():
            if k.endswith("num_batches_tracked"):
                continue
            shapes.setdefault(folded(k), {})[p] = "x".join(str(d) for d in v.shape) or "scalar"
    print("| tensor | " + " | ".join(PRESETS) + " |")
    print("|---|" + "---|" * len(PRESETS))
    for name, per in shapes.items():
        print(f"| `{name}` | " + " | ".join(per.get(p, "-") for p in PRESETS) + " |")


if __name__ == "__main__":
    main()
