"""The type stubs match the native module (mypy's stubtest), and the package type-checks."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import ROOT

pytest.importorskip("mypy", reason="mypy checks the stubs: pip install mypy")


def test_stubs_match_the_module():
    run = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "raptr", "--mypy-config-file",
         str(ROOT / "python/pyproject.toml")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stdout + run.stderr


def test_every_public_name_is_exported():
    import raptr
    import raptr._raptr as native

    public = {n for n in native.__all__ if not n.startswith("_")}
    radar = {"RadarDescription": raptr.radar.Description, "radar_heatmaps": raptr.radar.heatmaps,
             "CaptureReader": raptr.radar.CaptureReader}
    assert public - set(radar) <= set(raptr.__all__)
    assert all(getattr(native, name) is obj for name, obj in radar.items())
