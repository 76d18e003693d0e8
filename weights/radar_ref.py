"""NumPy reference of raptr's radar front end: DCA1000 captures, the signal chain, simulation.

Written from the description in README.md ("Radar front end"), independently of the Rust code,
in float64. The radar description is the same JSON the engine reads:

    {"adc_samples", "chirps_per_frame", "tx", "tdm_order" (optional), "rx",
     "virtual_antennas": [[along, across], ...]   (index tx * rx + r, half wavelengths),
     "sample_rate_hz", "chirp_slope_hz_per_s", "start_frequency_hz", "chirp_period_s",
     "lanes": "two_lane" | "four_lane",
     "processing": {"clutter_removal", "range_window", "angle_window", "angle_bins",
                    "doppler": null | {"window", "exclude_bins"}}}

and a grid is {"depth": [row 0 edge, last row edge], "lateral": [a, b], "rows", "columns"}.
"""

from __future__ import annotations

import numpy as np

C = 299_792_458.0


def window(name: str, n: int) -> np.ndarray:
    """Symmetric windows, as NumPy defines them."""
    if n <= 1:
        return np.ones(n)
    return {
        "none": np.ones(n),
        "hann": np.hanning(n),
        "hamming": np.hamming(n),
        "blackman": np.blackman(n),
    }[name]


def tdm_order(radar: dict) -> list[int]:
    return radar.get("tdm_order") or list(range(radar["tx"]))


def loops(radar: dict) -> int:
    return radar["chirps_per_frame"] // radar["tx"]


def frame_shape(radar: dict) -> tuple[int, int, int]:
    return radar["chirps_per_frame"], radar["rx"], radar["adc_samples"]


def decode(raw: bytes, radar: dict) -> np.ndarray:
    """One frame of int16 bytes -> complex [chirp, rx, sample]."""
    chirps, rx, n = frame_shape(radar)
    v = np.frombuffer(raw, dtype="<i2").astype(np.float64)
    if radar["lanes"] == "two_lane":
        g = v.reshape(-1, 4)  # [I0, I1, Q0, Q1] per pair of samples
        pairs = np.stack([g[:, 0] + 1j * g[:, 2], g[:, 1] + 1j * g[:, 3]], axis=1)
        return pairs.reshape(chirps, rx, n)
    g = v.reshape(chirps, n, 8)  # [I_rx0..I_rx3, Q_rx0..Q_rx3] per sample
    return (g[:, :, :4] + 1j * g[:, :, 4:]).transpose(0, 2, 1)


def encode(frame: np.ndarray, radar: dict) -> bytes:
    """complex [chirp, rx, sample] -> int16 bytes (rounded half to even, saturated)."""
    chirps, rx, n = frame_shape(radar)
    q = lambda x: np.clip(np.rint(x), -32768, 32767).astype("<i2")
    if radar["lanes"] == "two_lane":
        s = frame.reshape(-1, 2)
        g = np.stack([s[:, 0].real, s[:, 1].real, s[:, 0].imag, s[:, 1].imag], axis=1)
        return q(g).tobytes()
    s = frame.transpose(0, 2, 1)  # [chirp, sample, rx]
    return q(np.concatenate([s.real, s.imag], axis=2)).tobytes()


def azimuth_array(radar: dict) -> list[tuple[int, int, int]]:
    """(slot, rx, position) of the antennas with across == 0, by position."""
    out = []
    for slot, t in enumerate(tdm_order(radar)):
        for r in range(radar["rx"]):
            along, across = radar["virtual_antennas"][t * radar["rx"] + r]
            if across == 0:
                out.append((slot, r, int(along)))
    return sorted(out, key=lambda e: e[2])


def range_resolution(radar: dict) -> float:
    bandwidth = radar["chirp_slope_hz_per_s"] * radar["adc_samples"] / radar["sample_rate_hz"]
    return C / (2 * bandwidth)


def polar(frame: np.ndarray, radar: dict) -> np.ndarray:
    """Power [range bin, angle column], column j at sin(theta) = 2 j / N - 1."""
    p = radar["processing"]
    tx, n, L, N = radar["tx"], radar["adc_samples"], loops(radar), p["angle_bins"]
    array = azimuth_array(radar)
    # x[element, loop, sample]
    x = np.stack([frame[np.arange(L) * tx + slot, r, :] for slot, r, _ in array])
    if p.get("clutter_removal", True):
        x = x - x.mean(axis=1, keepdims=True)
    profiles = np.fft.fft(x * window(p.get("range_window", "none"), n), axis=2)
    scale = 1.0
    if p.get("doppler"):
        d = p["doppler"]
        w = window(d.get("window", "none"), L)[None, :, None]
        profiles = np.fft.fft(profiles * w, axis=1)
        k = np.fft.fftfreq(L, 1.0 / L)  # signed bin indices
        profiles = profiles[:, np.abs(k) >= d.get("exclude_bins", 0), :]
        scale = 1.0 / L
    spectrum_in = np.zeros((N, profiles.shape[1], n), dtype=complex)
    aw = window(p.get("angle_window", "none"), len(array))
    for i, (_, _, pos) in enumerate(array):
        spectrum_in[pos] = profiles[i] * aw[i]
    spectrum = np.fft.fft(spectrum_in, axis=0)  # [angle bin, slow, range]
    power = (np.abs(spectrum) ** 2).sum(axis=1) * scale  # [angle bin, range]
    columns = (N // 2 - np.arange(N)) % N  # column j <- FFT bin (N/2 - j) mod N
    return power[columns].T


def resample(power: np.ndarray, radar: dict, grid: dict) -> np.ndarray:
    """Bilinear (range, sin theta) -> the grid's (depth row, lateral column) cells."""
    M, N = power.shape
    (d0, d1), (l0, l1) = grid["depth"], grid["lateral"]
    rows, cols = grid["rows"], grid["columns"]
    depth = d0 + (d1 - d0) * (np.arange(rows) + 0.5) / rows
    lateral = l0 + (l1 - l0) * (np.arange(cols) + 0.5) / cols
    out = np.zeros((rows, cols))
    for i, z in enumerate(depth):
        for j, x in enumerate(lateral):
            r = np.hypot(z, x)
            if z <= 0:
                continue
            m = r / range_resolution(radar)
            a = (x / r + 1) * N / 2
            m0, a0 = int(np.floor(m)), int(np.floor(a))
            if m0 + 1 >= M:
                continue
            tm, ta = m - m0, a - a0
            a0, a1 = a0 % N, (a0 + 1) % N
            out[i, j] = ((1 - tm) * (1 - ta) * power[m0, a0] + (1 - tm) * ta * power[m0, a1]
                         + tm * (1 - ta) * power[m0 + 1, a0] + tm * ta * power[m0 + 1, a1])
    return out


def array_axes(view: str, p: np.ndarray) -> np.ndarray:
    """A radar-frame point (x, y, z) as (along, across, depth) for the view's radar."""
    return p if view == "horizontal" else p[[1, 0, 2]]


def simulate(radar: dict, view: str, reflectors: list[dict], start: float) -> np.ndarray:
    """Noise-free beat signal, complex [chirp, rx, sample] (far field, see README.md)."""
    chirps, rx, n = frame_shape(radar)
    order = tdm_order(radar)
    lam = C / radar["start_frequency_hz"]
    out = np.zeros((chirps, rx, n), dtype=complex)
    k = np.arange(n)
    for c in range(chirps):
        t = start + c * radar["chirp_period_s"]
        tx = order[c % radar["tx"]]
        for r in range(rx):
            pa, pb = radar["virtual_antennas"][tx * rx + r]
            for ref in reflectors:
                pos = np.asarray(ref["position"], float) + np.asarray(ref.get("velocity", [0, 0, 0]), float) * t
                along, across, depth = array_axes(view, pos)
                R = np.sqrt(along**2 + across**2 + depth**2)
                tau = (2 * R - (pa * along + pb * across) / R * lam / 2) / C
                phase = 2 * np.pi * radar["start_frequency_hz"] * tau
                step = 2 * np.pi * radar["chirp_slope_hz_per_s"] * tau / radar["sample_rate_hz"]
                out[c, r] += ref["amplitude"] * np.exp(1j * (phase + step * k))
    return out
