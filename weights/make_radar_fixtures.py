"""Regenerates `fixtures/radar/`: small radar captures and the NumPy reference's heatmaps.

    python weights/make_radar_fixtures.py

Per case (`two-lane`: no Doppler FFT, Hann range window, Hamming angle window, the range FFT
zero-padded to twice the samples; `four-lane`: a Hann Doppler FFT without the zero bin, Blackman
range window, no padding): `CASE.json` (the radar
description, the grid, the view, the reflectors and each frame's start time), `CASE.bin` (the
noise-free simulated frames as a DCA1000 capture) and `CASE-expected.npz` (`polar`
[frames, range bins, angle bins] and `heatmap` [frames, rows, columns], float64). The Rust tests
(tests/radar.rs) read the capture with raptr's reader and hold its chain and simulator to these.
Only NumPy is needed; the output is deterministic.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import radar_ref as ref

OUT = Path(__file__).parent / "fixtures" / "radar"

# An IWR1843-like array, small: TX0 and TX2 give the azimuth antennas 0..3 and 4..7, TX1 (half
# a wavelength up) four elevated ones; 16 loops of 3 chirps, 64 samples a chirp.
BASE = {
    "adc_samples": 64,
    "chirps_per_frame": 48,
    "tx": 3,
    "tdm_order": [0, 2, 1],
    "rx": 4,
    "virtual_antennas": [[r, 0] for r in range(4)] + [[2 + r, 1] for r in range(4)]
    + [[4 + r, 0] for r in range(4)],
    "sample_rate_hz": 2.0e6,
    "chirp_slope_hz_per_s": 60.0e12,
    "start_frequency_hz": 77.0e9,
    "chirp_period_s": 40.0e-6,
}

CASES = {
    "two-lane": {
        "radar": {**BASE, "lanes": "two_lane", "processing": {
            "clutter_removal": True, "range_window": "hann", "angle_window": "hamming",
            "angle_bins": 32, "range_bins": 128, "doppler": None}},
        "view": "horizontal",
        "grid": {"depth": [4.0, 0.0], "lateral": [-2.0, 2.0], "rows": 24, "columns": 20},
    },
    "four-lane": {
        "radar": {**BASE, "lanes": "four_lane", "processing": {
            "clutter_removal": False, "range_window": "blackman", "angle_window": "none",
            "angle_bins": 16, "doppler": {"window": "hann", "exclude_bins": 1}}},
        "view": "vertical",
        "grid": {"depth": [5.0, 0.5], "lateral": [-1.5, 2.5], "rows": 18, "columns": 16},
    },
}

REFLECTORS = [
    {"position": [0.4, 0.1, 2.0], "velocity": [0.0, 0.0, -0.8], "amplitude": 900.0},
    {"position": [-0.6, -0.3, 3.1], "velocity": [0.3, 0.0, 0.5], "amplitude": 500.0},
    {"position": [0.2, 0.5, 1.2], "velocity": [0.0, 0.0, 0.0], "amplitude": 700.0},
]

FRAME_STARTS = [0.0, 1.0 / 15]


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, case in CASES.items():
        radar = case["radar"]
        frames = [ref.simulate(radar, case["view"], REFLECTORS, t) for t in FRAME_STARTS]
        raw = b"".join(ref.encode(f, radar) for f in frames)
        (OUT / f"{name}.bin").write_bytes(raw)
        frame_bytes = len(raw) // len(frames)
        decoded = [ref.decode(raw[i * frame_bytes:(i + 1) * frame_bytes], radar) for i in range(len(frames))]
        polar = np.stack([ref.polar(f, radar) for f in decoded])
        heatmap = np.stack([ref.heatmap(f, radar, case["grid"]) for f in decoded])
        np.savez(OUT / f"{name}-expected.npz", polar=polar, heatmap=heatmap)
        spec = {**case, "reflectors": REFLECTORS, "frame_starts": FRAME_STARTS}
        (OUT / f"{name}.json").write_text(json.dumps(spec, indent=1) + "\n")
        print(f"{name}: {len(frames)} frames, {len(raw)} bytes, peak power {heatmap.max():.4g}")


if __name__ == "__main__":
    main()
