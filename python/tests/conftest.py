"""What the tests share: the repository's files and the `raptr-infer` binary they compare with.

`RAPTR_INFER` names the binary (`.ci/run` sets it to the release build); by default the
repository's `target/release/raptr-infer`, which `cargo build --release` makes.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
BUNDLED_SAMPLE = ROOT / "weights/bundled/sample-mmvr-00383.npz"
TINY = ROOT / "weights/fixtures/tiny"
MMVR_SMALL = ROOT / "weights/fixtures/mmvr-small"


def cli_binary() -> Path:
    path = Path(os.environ.get("RAPTR_INFER", ROOT / "target/release/raptr-infer"))
    if not path.is_file():
        pytest.fail(f"{path} is missing: build it (cargo build --release) or set RAPTR_INFER")
    return path


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """Runs raptr-infer; a non-zero exit fails the test with its error output."""
    run = subprocess.run(
        [str(cli_binary()), *map(str, args)], capture_output=True, text=True, check=False
    )
    if run.returncode != 0:
        pytest.fail(f"raptr-infer {' '.join(map(str, args))}: exit {run.returncode}\n{run.stderr}")
    return run


def cli_json(*args: str | Path) -> dict:
    return json.loads(cli(*args, "-o", "-", "-q").stdout)


def assert_reports_equal(a: dict, b: dict) -> None:
    """Counts exact, sums within 1e-12 relative (a merge adds them in another order)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_reports_equal(a[k], b[k])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_reports_equal(x, y)
    elif isinstance(a, float) and not isinstance(b, int):
        assert math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-300), (a, b)
    else:
        assert a == b


def golden_input(fixture: Path, tmp_path: Path) -> Path:
    """The golden fixture's input maps as an input file of raptr-infer."""
    golden = np.load(fixture / "golden.npz")
    path = tmp_path / f"{fixture.name}-input.npz"
    np.savez(path, hor=golden["input.hor"], ver=golden["input.ver"])
    return path


@pytest.fixture(scope="session")
def estimator():
    import raptr

    return raptr.Estimator()


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory) -> Path:
    """Eight synthetic scenes (seed 5) of the bundled model's shapes."""
    import raptr

    path = tmp_path_factory.mktemp("synth") / "scenes"
    raptr.synthesize(path, 8, seed=5)
    return path
