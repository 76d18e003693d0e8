"""raptr.distributed on local clusters of Ray and Dask: the report equals raptr-infer eval's,
saved predictions are identical, and failed or killed shards are retried by the engine.

The equality and injected-failure tests run in CI, each engine's in one cluster start; the
layout matrix and the killed-worker test are marked `cluster` (`pytest -m cluster`)."""

from __future__ import annotations

import json
import time

import pytest

import raptr
import raptr.distributed
from conftest import ROOT, assert_reports_equal, cli

ENGINES = ["ray", "dask"]


def engine_available(engine: str) -> None:
    pytest.importorskip("ray" if engine == "ray" else "distributed")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    path = tmp_path_factory.mktemp("distributed") / "scenes"
    raptr.synthesize(path, 16, seed=11)
    return path


@pytest.fixture(scope="module")
def whole(scenes, tmp_path_factory):
    """raptr-infer eval of the whole dataset: its report and saved predictions."""
    tmp = tmp_path_factory.mktemp("whole")
    cli("eval", scenes, "-o", tmp / "report.json", "--save-predictions", tmp / "p.jsonl", "-q")
    return json.loads((tmp / "report.json").read_text()), (tmp / "p.jsonl").read_text()


def comparable(report: dict) -> dict:
    """A report without what records its shards (their list, their samples' digests)."""
    return {k: v for k, v in report.items() if k not in ("shards", "content_sha256")}


def timed(engine: str, what: str, run):
    t0 = time.perf_counter()
    result = run()
    print(f"{engine} {what}: {time.perf_counter() - t0:.1f} s")
    return result


@pytest.mark.parametrize("engine", ENGINES)
def test_the_report_equals_the_cli_and_a_failed_shard_is_retried(engine, scenes, whole,
                                                                  tmp_path):
    engine_available(engine)
    want, want_predictions = whole
    saved = tmp_path / "predictions.jsonl"
    report = timed(engine, "equality", lambda: raptr.distributed.evaluate(
        scenes, engine=engine, workers=2, save_predictions=saved, progress=False))
    assert sorted(report.shards) == sorted(f"{i}/8" for i in range(8))
    assert_reports_equal(comparable(json.loads(report.to_json())), comparable(want))
    assert saved.read_text() == want_predictions
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    # The first attempt of shard 3 raises: the engine retries it, every sample counts once.
    marker = tmp_path / "failed-once"
    retried = timed(engine, "injected failure", lambda: raptr.distributed.evaluate(
        scenes, engine=engine, workers=2, progress=False, _fault=(3, "raise", str(marker))))
    assert marker.exists()
    assert_reports_equal(comparable(json.loads(retried.to_json())), comparable(want))


@pytest.mark.parametrize("engine", ENGINES)
def test_a_shard_that_keeps_failing_fails_the_run_naming_it(engine, scenes, tmp_path):
    engine_available(engine)
    with pytest.raises(raptr.distributed.ShardFailed, match="shard 1/4"):
        raptr.distributed.evaluate(scenes, engine=engine, workers=2, shards=4, max_retries=0,
                                   progress=False, _fault=(1, "raise", str(tmp_path / "m")))


def test_bad_options_are_refused_before_any_cluster_starts(scenes):
    with pytest.raises(raptr.OptionsError, match="engine"):
        raptr.distributed.evaluate(scenes, engine="spark")
    with pytest.raises(raptr.OptionsError, match="thresold"):
        raptr.distributed.evaluate(scenes, thresold=0.3)
    with pytest.raises(raptr.OptionsError, match="workers"):
        raptr.distributed.evaluate(scenes, workers=0)


@pytest.mark.cluster
@pytest.mark.parametrize("engine", ENGINES)
def test_a_killed_worker_is_replaced_and_its_shard_retried(engine, scenes, whole, tmp_path):
    engine_available(engine)
    marker = tmp_path / "killed-once"
    report = timed(engine, "killed worker", lambda: raptr.distributed.evaluate(
        scenes, engine=engine, workers=2, progress=False, _fault=(5, "kill", str(marker))))
    assert marker.exists()
    assert_reports_equal(comparable(json.loads(report.to_json())), comparable(whole[0]))


HIBER_MODEL = ROOT / "weights/fixtures/hiber-layout/model.safetensors"


def hiber_layout(root, files: int = 6):
    """A HIBER-layout category of one sequence: `files` heatmap files of 2 frames each at the
    hiber-layout model's map shapes, and its 3D poses (one person a file)."""
    import numpy as np

    rng = np.random.default_rng(3)
    est = raptr.Estimator(HIBER_MODEL)
    (d, w), (_, h) = est.config["hor_shape"], est.config["ver_shape"]
    for view, cols in [("HORIZONTAL", w), ("VERTICAL", h)]:
        folder = root / "WALK" / f"{view}_HEATMAPS" / "01_01"
        folder.mkdir(parents=True)
        for f in range(files):
            np.save(folder / f"{f:04d}.npy", rng.random((2, d, cols)) + 0.1)
    poses = np.stack([rng.uniform([-1, -1, 2], [1, 1, 5], (1, 14, 3)) for _ in range(files)])
    (root / "WALK/ANNOTATIONS/3DPOSE").mkdir(parents=True)
    np.save(root / "WALK/ANNOTATIONS/3DPOSE/01_01.npy", poses)
    return root


@pytest.mark.cluster
@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("layout", ["raptr", "mmvr", "hiber"])
def test_every_layout_equals_the_cli(engine, layout, scenes, tmp_path):
    engine_available(engine)
    weights = None
    if layout == "raptr":
        path = scenes
    elif layout == "mmvr":
        path = ROOT / "weights/fixtures/mmvr-sample"
    else:
        path, weights = hiber_layout(tmp_path / "hiber"), HIBER_MODEL
    flags = [] if weights is None else ["--weights", weights]
    cli("eval", path, *flags, "--threshold", "0.05", "-o", tmp_path / "cli.json", "-q")
    report = raptr.distributed.evaluate(path, weights, engine=engine, workers=2,
                                        threshold=0.05, progress=False)
    if layout == "hiber":
        assert report.metrics["frames"] == report.metrics["labelled"] == 6
    assert_reports_equal(comparable(json.loads(report.to_json())),
                         comparable(json.loads((tmp_path / "cli.json").read_text())))


def test_the_slurm_array_commands_merge_to_the_whole(scenes, tmp_path):
    import os
    import subprocess

    from conftest import cli_binary

    env = {**os.environ, "DATASET": str(scenes), "OUT": str(tmp_path / "reports"),
           "RAPTR_INFER": str(cli_binary()), "SLURM_ARRAY_TASK_COUNT": "3"}
    for task in range(3):
        subprocess.run([str(ROOT / "examples/slurm/eval-array.sh")], check=True,
                       env={**env, "SLURM_ARRAY_TASK_ID": str(task)}, capture_output=True)
    subprocess.run([str(ROOT / "examples/slurm/merge.sh")], check=True, env=env,
                   capture_output=True)
    merged = json.loads((tmp_path / "reports/report.json").read_text())
    cli("eval", scenes, "-o", tmp_path / "whole.json", "-q")
    assert sorted(merged["shards"]) == ["0/3", "1/3", "2/3"]
    assert_reports_equal(comparable(merged),
                         comparable(json.loads((tmp_path / "whole.json").read_text())))
