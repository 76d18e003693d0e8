"""raptr.radar equals raptr-infer heatmaps on a simulated capture."""

from __future__ import annotations

import numpy as np
import pytest

import raptr
from conftest import ROOT, cli

IWR1843 = ROOT / "weights/radar/iwr1843.json"


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("radar")
    hor, ver = tmp / "h.bin", tmp / "v.bin"
    cli("simulate-raw", "--radar", IWR1843, "--person", "7", "--frames", "3",
        "--hor", hor, "--ver", ver)
    return tmp, hor, ver


@pytest.mark.parametrize("grid", ["mmvr", "hiber"])
def test_heatmaps_equal_the_cli(captures, grid):
    tmp, hor, ver = captures
    desc = raptr.radar.Description(IWR1843)
    assert desc.frame_bytes > 0 and desc.to_dict()["lanes"]
    out = tmp / f"{grid}.npz"
    cli("heatmaps", "--hor", hor, "--ver", ver, "--radar", IWR1843, "--grid", grid,
        "--frames", "1", "-o", out)
    want = np.load(out)
    for path, view, key in [(hor, "horizontal", "hor"), (ver, "vertical", "ver")]:
        got = raptr.radar.heatmaps(path, desc, grid=grid, view=view)
        assert got.shape[0] == 3
        np.testing.assert_array_equal(got, want[key][:, 0])


def test_the_capture_reader_gives_each_raw_frame(captures, tmp_path):
    _, hor, _ = captures
    desc = raptr.radar.Description(IWR1843)
    d = desc.to_dict()
    frames = list(raptr.radar.CaptureReader(hor, desc))
    assert len(frames) == 3
    assert frames[0].shape == (d["chirps_per_frame"], d["rx"], d["adc_samples"])
    assert frames[0].dtype == np.complex64 and np.abs(frames[0]).max() > 0
    # A capture cut inside a frame: the reader says how many bytes the last one has.
    cut = tmp_path / "cut.bin"
    cut.write_bytes(hor.read_bytes()[: desc.frame_bytes + 100])
    reader = raptr.radar.CaptureReader(cut, desc)
    next(reader)
    with pytest.raises(raptr.InputError, match="frame 1 is truncated: 100 of"):
        next(reader)


def test_bad_options_are_refused(captures):
    _, hor, _ = captures
    desc = raptr.radar.Description(IWR1843)
    with pytest.raises(raptr.OptionsError, match="view"):
        raptr.radar.heatmaps(hor, desc, view="sideways")
    with pytest.raises(raptr.FileError):
        raptr.radar.Description(IWR1843.with_name("missing.json"))
