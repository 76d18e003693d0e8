"""Every error kind raises its class, with the Python base classes callers expect."""

from __future__ import annotations

import json

import numpy as np
import pytest

import raptr
from conftest import TINY


def test_input_errors_are_value_errors(estimator):
    hor = np.zeros((1, 4, 256, 128), np.float32)
    with pytest.raises(raptr.InputError, match="hor") as e:
        estimator.infer(hor[..., :5], hor)
    assert isinstance(e.value, ValueError) and isinstance(e.value, raptr.RaptrError)
    with pytest.raises(raptr.InputError, match="float32, float64 or float16"):
        estimator.infer(hor.astype(np.int32), hor)
    with pytest.raises(raptr.InputError, match="dimensions"):
        estimator.infer(hor[0, 0], hor)
    with pytest.raises(raptr.InputError, match="NumPy array"):
        estimator.infer([1.0, 2.0], hor)


def test_option_errors_are_value_errors(estimator):
    hor = np.zeros((1, 4, 256, 128), np.float32)
    with pytest.raises(raptr.OptionsError, match="threshold") as e:
        estimator.infer(hor, hor, threshold=2.0)
    assert isinstance(e.value, ValueError)
    with pytest.raises(raptr.OptionsError, match="threads 100000"):
        raptr.Estimator(threads=100000)
    with pytest.raises(raptr.OptionsError, match="kernels"):
        raptr.Estimator(kernels="sse9")
    with pytest.raises(raptr.OptionsError, match="shard"):
        raptr.evaluate(raptr.open_dataset(TINY.parent / "mmvr-sample"), estimator, shard=(2, 2))


def test_file_errors_are_os_errors(tmp_path):
    missing = tmp_path / "missing.safetensors"
    with pytest.raises(raptr.FileError) as e:
        raptr.Estimator(missing)
    assert isinstance(e.value, OSError)
    assert e.value.filename == str(missing)
    with pytest.raises(raptr.FileError):
        raptr.read_heatmaps(tmp_path / "missing.npz")


def test_weight_and_calibration_errors(tmp_path):
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes((TINY / "model.safetensors").read_bytes()[:1000])
    with pytest.raises(raptr.WeightsError, match="truncated"):
        raptr.Estimator(truncated)
    calib = json.loads((TINY.parent / "calib.json").read_text())
    calib["radar_to_world"]["R"][0] = [2.0, 0.0, 0.0]
    bad = tmp_path / "calib.json"
    bad.write_text(json.dumps(calib))
    with pytest.raises(raptr.CalibrationError, match="rotation"):
        raptr.Estimator(TINY / "model.safetensors", bad)


def test_evaluation_errors(estimator, synthetic, tmp_path):
    dataset = raptr.open_dataset(synthetic)
    a = raptr.evaluate(dataset, estimator, shard="0/2")
    b = raptr.evaluate(dataset, estimator, shard="1/2", threshold=0.1)
    with pytest.raises(raptr.EvaluationError, match="threshold"):
        raptr.EvalReport.merge([a, b])
    with pytest.raises(raptr.EvaluationError, match="1 of 2 shards"):
        raptr.EvalReport.merge([a])
    with pytest.raises(raptr.EvaluationError, match="not an eval report"):
        raptr.EvalReport.from_json("{}")
