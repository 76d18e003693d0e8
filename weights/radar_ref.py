"""NumPy reference of raptr's radar front end: DCA1000 captures, the signal chain, simulation.

Written from the description in docs/radar.md, independently of the Rust code, in float64. The radar description is the same JSON the engine reads:

    {"adc_samples", "chirps_per_frame", "tx", "tdm_order" (optional), "rx",
     "virtual_antennas": [[along, across], ...]   (index tx * rx + r, half wavelengths),
     "sample_rate_hz", "chirp_slope_hz_per_s", "start_frequency_hz", "chirp_period_s",
     "lanes": "two_lane" | "four_lane",
     "processing": {"clutter_removal", "range_window", "angle_window", "angle_bins",
                    "range_bins" (optional), "doppler": null | {"window", "exclude_bins"}}}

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


def range_bins(radar: dict) -> int:
    return radar["processing"].get("range_bins") or radar["adc_samples"]


def range_bin_m(radar: dict) -> float:
    return range_resolution(radar) * radar["adc_samples"] / range_bins(radar)


def array_profiles(frame: np.ndarray, radar: dict) -> tuple[np.ndarray, list, float]:
    """The azimuth array's range profiles [element, slow (loop or kept Doppler bin), range bin]
    with the angle window applied, the array, and the power scale."""
    p = radar["processing"]
    tx, n, L = radar["tx"], radar["adc_samples"], loops(radar)
    array = azimuth_array(radar)
    # x[element, loop, sample]
    x = np.stack([frame[np.arange(L) * tx + slot, r, :] for slot, r, _ in array])
    if p.get("clutter_removal", True):
        x = x - x.mean(axis=1, keepdims=True)
    profiles = np.fft.fft(x * window(p.get("range_window", "none"), n), n=range_bins(radar), axis=2)
    scale = 1.0
    if p.get("doppler"):
        d = p["doppler"]
        w = window(d.get("window", "none"), L)[None, :, None]
        profiles = np.fft.fft(profiles * w, axis=1)
        k = np.fft.fftfreq(L, 1.0 / L)  # signed bin indices
        profiles = profiles[:, np.abs(k) >= d.get("exclude_bins", 0), :]
        scale = 1.0 / L
    aw = window(p.get("angle_window", "none"), len(array))
    return profiles * aw[:, None, None], array, scale


def polar(frame: np.ndarray, radar: dict) -> np.ndarray:
    """Power [range bin, angle column], column j at the spectral variable u = 2 j / N - 1
    (sin(theta) * stretch): the zero-padded array's angle FFT, its power summed over the slow
    axis."""
    N = radar["processing"]["angle_bins"]
    profiles, array, scale = array_profiles(frame, radar)
    spectrum_in = np.zeros((N,) + profiles.shape[1:], dtype=complex)
    for i, (_, _, pos) in enumerate(array):
        spectrum_in[pos] = profiles[i]
    spectrum = np.fft.fft(spectrum_in, axis=0)  # [angle bin, slow, range]
    power = (np.abs(spectrum) ** 2).sum(axis=1) * scale  # [angle bin, range]
    columns = (N // 2 - np.arange(N)) % N  # column j <- FFT bin (N/2 - j) mod N
    return power[columns].T


def lag_sums(frame: np.ndarray, radar: dict) -> np.ndarray:
    """[range bin, lag] sums of x_p conj(x_q) over the slow axis and the element pairs whose
    positions differ by the lag: P(s) = sum over l of R_l e^{i pi l s} (R_-l = conj R_l)."""
    profiles, array, scale = array_profiles(frame, radar)
    positions = [pos for _, _, pos in array]
    sums = np.zeros((profiles.shape[2], max(positions) + 1), dtype=complex)
    for a, pa in enumerate(positions):
        for b, pb in enumerate(positions):
            if pa >= pb:
                sums[:, pa - pb] += (profiles[a] * profiles[b].conj()).sum(axis=0)
    return sums * scale


MAX_PIECE = 0.01  # the widest piece of a cell's arc, in sin(theta), or 0.25 / lags if narrower


def arcs(r: float, x: tuple[float, float], z: tuple[float, float]) -> list[tuple[float, float]]:
    """The sin(theta) intervals of the points at range r inside the rectangle x by z."""
    (x0, x1), (z0, z1) = x, z
    if r < z0:
        return []
    inner = np.sqrt(max(0.0, 1 - (z1 / r) ** 2))
    outer = np.sqrt(max(0.0, 1 - (z0 / r) ** 2))
    lo, hi = max(x0 / r, -1.0), min(x1 / r, 1.0)
    bands = [(-outer, outer)] if inner == 0 else [(-outer, -inner), (inner, outer)]
    return [(max(a, lo), min(b, hi)) for a, b in bands if min(b, hi) > max(a, lo)]


def cell_max(sums: np.ndarray, pieces: list[tuple[int, float, float]]) -> float:
    """The most power over a cell's pieces (bin, middle and half width in the spectral variable
    u): per piece the most of P's second-order Taylor expansion about its middle on the piece."""
    best = 0.0
    lags = np.arange(sums.shape[1])
    for m, s, h in pieces:
        w = sums[m] * np.exp(1j * np.pi * lags * s)
        value = w[0].real + 2 * w[1:].real.sum()
        slope = -2 * np.pi * (lags * w.imag).sum()
        curvature = -2 * np.pi**2 * (lags**2 * w.real).sum()
        if curvature < 0 and abs(slope) <= -curvature * h:
            top = value - slope**2 / (2 * curvature)
        else:
            top = value + abs(slope) * h + curvature * h * h / 2
        best = max(best, top)
    return best


def stretch(radar: dict) -> float:
    """The angle spectrum's variable over sin(theta): the sweep's centre frequency (the phases a
    symmetric range window keeps are the middle sample's) over its start frequency (whose half
    wavelengths space the antennas)."""
    f0 = radar["start_frequency_hz"]
    middle = radar["chirp_slope_hz_per_s"] * (radar["adc_samples"] - 1) / (2 * radar["sample_rate_hz"])
    return (f0 + middle) / f0


def heatmap(frame: np.ndarray, radar: dict, grid: dict) -> np.ndarray:
    """The grid's cells (depth row, lateral column), each the most power inside it: over every
    range bin crossing the cell, the arc of the cell at that range in pieces of at most
    MAX_PIECE in sin(theta), evaluated at the spectral variable sin(theta) * stretch."""
    sums = lag_sums(frame, radar)
    bins, bin_m = sums.shape[0], range_bin_m(radar)
    widest = min(MAX_PIECE, 0.25 / sums.shape[1])
    (d0, d1), (l0, l1) = grid["depth"], grid["lateral"]
    rows, cols = grid["rows"], grid["columns"]
    depth_edges = d0 + (d1 - d0) * np.arange(rows + 1) / rows
    lateral_edges = l0 + (l1 - l0) * np.arange(cols + 1) / cols
    out = np.zeros((rows, cols))
    for i in range(rows):
        z0, z1 = sorted(depth_edges[i:i + 2])
        z0 = max(z0, 0.0)
        if z1 <= 0:
            continue
        for j in range(cols):
            x0, x1 = sorted(lateral_edges[j:j + 2])
            near = np.hypot(min(max(0.0, x0), x1), z0)
            far = np.hypot(max(abs(x0), abs(x1)), z1)
            pieces = []
            for m in range(max(1, int(np.ceil(near / bin_m))), min(bins - 1, int(np.floor(far / bin_m))) + 1):
                for s0, s1 in arcs(m * bin_m, (x0, x1), (z0, z1)):
                    count = max(1, int(np.ceil((s1 - s0) / widest)))
                    width = (s1 - s0) / count
                    pieces += [(m, s0 + width * (k + 0.5), width / 2) for k in range(count)]
            if not pieces:
                zc, xc = (z0 + z1) / 2, (x0 + x1) / 2
                m = int(round(np.hypot(zc, xc) / bin_m))
                if 1 <= m < bins:
                    pieces = [(m, xc / np.hypot(zc, xc), 0.0)]
            k = stretch(radar)
            out[i, j] = cell_max(sums, [(m, u * k, h * k) for m, u, h in pieces])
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
