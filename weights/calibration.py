"""Calibration (contract section 2): normalised -> metric radar -> world, camera and image pixels.

The JSON layout (the engine reads the same file):

    {"axes": {"x": [a, b], "y": [a, b], "z": [a, b]},          metric = a + (b - a) * u
     "radar_to_world": {"R": 3x3, "t": 3},                     world = R @ radar + t
     "radar_to_camera": {"R": 3x3, "t": 3},                    optional, with "camera"
     "camera": {"fx", "fy", "cx", "cy", "width", "height",
                "distortion": [k1, k2, p1, p2, k3]}}            Brown-Conrady, OpenCV order
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch


@dataclass
class Calibration:
    raw: dict

    @staticmethod
    def load(path: Path) -> "Calibration":
        return Calibration(json.loads(Path(path).read_text()))

    def to_metric(self, u: torch.Tensor) -> torch.Tensor:
        ranges = [self.raw["axes"][a] for a in ("x", "y", "z")]
        lo = torch.tensor([r[0] for r in ranges], dtype=u.dtype)
        hi = torch.tensor([r[1] for r in ranges], dtype=u.dtype)
        return lo + (hi - lo) * u

    def _rigid(self, key: str, p: torch.Tensor) -> torch.Tensor:
        R = torch.tensor(self.raw[key]["R"], dtype=p.dtype)
        t = torch.tensor(self.raw[key]["t"], dtype=p.dtype)
        return p @ R.T + t

    def to_world(self, radar: torch.Tensor) -> torch.Tensor:
        return self._rigid("radar_to_world", radar)

    def to_image(self, radar: torch.Tensor) -> torch.Tensor:
        """Pinhole projection with Brown-Conrady distortion, `[..., 2]` pixels (u, v)."""
        cam = self._rigid("radar_to_camera", radar)
        c = self.raw["camera"]
        k1, k2, p1, p2, k3 = c["distortion"]
        x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return torch.stack((c["fx"] * xd + c["cx"], c["fy"] * yd + c["cy"]), -1)
