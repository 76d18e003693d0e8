"""Evaluation from Python equals raptr-infer eval's; shards merge to the whole."""

from __future__ import annotations

import json

import numpy as np
import pytest

import raptr
from conftest import assert_reports_equal, cli


def test_the_dataset_reads_its_samples(synthetic):
    dataset = raptr.open_dataset(synthetic)
    assert len(dataset) == 8 and dataset.layout == "raptr"
    sample = dataset[0]
    assert sample.hor.shape == (4, 256, 128) and sample.hor.dtype == np.float32
    assert sample.joints.ndim == 3 and sample.joints.shape[1:] == (17, 3)
    assert dataset[-1].name == dataset.names[-1]
    with pytest.raises(IndexError):
        dataset[8]


def test_evaluate_equals_the_cli_and_shards_merge_to_the_whole(estimator, synthetic, tmp_path):
    dataset = raptr.open_dataset(synthetic)
    whole = raptr.evaluate(dataset, estimator, batch_size=3)
    cli_report = tmp_path / "cli.json"
    run = cli("eval", synthetic, "-o", cli_report, "-q", "--batch-size", "3")
    assert whole.table() == run.stdout
    assert_reports_equal(json.loads(whole.to_json()), json.loads(cli_report.read_text()))
    # Two shards, merged in either order, equal the whole.
    parts = [raptr.evaluate(dataset, estimator, shard=(i, 2), batch_size=2) for i in (1, 0)]
    merged = raptr.EvalReport.merge(parts)
    whole_json = json.loads(whole.to_json())
    merged_json = json.loads(merged.to_json())
    # The shards each record the digest of the samples they read; the rest is the whole's.
    for report in (whole_json, merged_json):
        report.pop("shards")
        report.pop("content_sha256")
    assert_reports_equal(merged_json, whole_json)
    assert merged.metrics["labelled"] == whole.metrics["labelled"] > 0
    # A shard report of the CLI merges with one of Python.
    cli("eval", synthetic, "--shard", "1/2", "-o", tmp_path / "cli-1.json", "-q")
    from_cli = raptr.EvalReport.from_json((tmp_path / "cli-1.json").read_text())
    mixed = raptr.EvalReport.merge([parts[1], from_cli])
    assert mixed.table() == whole.table()


def test_saved_predictions_evaluate_alike(estimator, synthetic, tmp_path):
    dataset = raptr.open_dataset(synthetic)
    saved = tmp_path / "predictions.jsonl"
    direct = raptr.evaluate(dataset, estimator, save_predictions=saved)
    assert not list(tmp_path.glob(".*partial*"))
    lines = saved.read_text().splitlines()
    assert len(lines) == 1 + len(dataset)
    again = raptr.evaluate(dataset, saved)
    assert again.table() == direct.table()
    cli_saved = tmp_path / "cli.jsonl"
    cli("eval", synthetic, "--save-predictions", cli_saved, "-q")
    assert [json.loads(x) for x in cli_saved.read_text().splitlines()[1:]] == [
        json.loads(x) for x in lines[1:]
    ]


def test_progress_is_called_each_batch_and_may_stop_the_run(estimator, synthetic):
    dataset = raptr.open_dataset(synthetic)
    seen = []
    raptr.evaluate(dataset, estimator, batch_size=3, progress=lambda d, t: seen.append((d, t)))
    assert seen[-1] == (8, 8) and len(seen) >= 3

    def stop(done, total):
        raise RuntimeError("stop here")

    with pytest.raises(RuntimeError, match="stop here"):
        raptr.evaluate(dataset, estimator, batch_size=3, progress=stop)


def test_skip_bad_lists_a_failed_sample(estimator, synthetic, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(synthetic, copy)
    (copy / "00003.npz").write_bytes(b"not an archive")
    dataset = raptr.open_dataset(copy)
    with pytest.raises(raptr.SampleFailedError, match="00003"):
        raptr.evaluate(dataset, estimator)
    report = raptr.evaluate(dataset, estimator, skip_bad=True)
    assert [f[0].endswith("00003.npz") for f in report.failed] == [True]
    assert report.failed[0][1] == "unreadable"
