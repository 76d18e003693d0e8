"""Inference from Python equals raptr-infer's, for every dtype and layout, bad samples alone."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import raptr
from conftest import BUNDLED_SAMPLE, MMVR_SMALL, TINY, cli_json, golden_input


def assert_same_as_cli(results: list[raptr.SampleResult], report: dict) -> None:
    """Poses bit-identical to the CLI's JSON: scores as f32, joints as the f32 of its f64."""
    assert len(results) == len(report["samples"])
    for result, sample in zip(results, report["samples"]):
        assert result.ok, result.error
        assert len(result.poses) == len(sample["poses"])
        for pose, want in zip(result.poses, sample["poses"]):
            assert pose.query == want["query"]
            assert pose.score == np.float32(want["score"])
            world = np.array([j["world"] for j in want["joints"]], dtype=np.float32)
            radar = np.array([j["radar"] for j in want["joints"]], dtype=np.float32)
            np.testing.assert_array_equal(pose.joints, world)
            np.testing.assert_array_equal(pose.radar, radar)
            if "pixel" in want["joints"][0]:
                pixel = np.array([j["pixel"] for j in want["joints"]], dtype=np.float32)
                np.testing.assert_array_equal(pose.pixel, pixel)


@pytest.mark.parametrize("fixture", [TINY, MMVR_SMALL], ids=["tiny", "mmvr-small"])
def test_golden_fixtures_equal_the_cli(fixture, tmp_path):
    path = golden_input(fixture, tmp_path)
    weights = fixture / "model.safetensors"
    est = raptr.Estimator(weights)
    hor, ver = raptr.read_heatmaps(path, est)
    report = cli_json(path, "--weights", weights, "--threshold", "0")
    results = est.infer(hor, ver, threshold=0.0)
    assert sum(len(r.poses) for r in results) > 0
    assert_same_as_cli(results, report)


def test_bundled_sample_equals_the_cli(estimator):
    hor, ver = raptr.read_heatmaps(BUNDLED_SAMPLE)
    report = cli_json(BUNDLED_SAMPLE, "--threshold", "0.05")
    results = estimator.infer(hor, ver, threshold=0.05)
    assert_same_as_cli(results, report)


def sample_maps(n: int = 3):
    golden = np.load(TINY / "golden.npz")
    hor, ver = golden["input.hor"], golden["input.ver"]
    reps = -(-n // len(hor))
    return np.concatenate([hor] * reps)[:n].copy(), np.concatenate([ver] * reps)[:n].copy()


@pytest.fixture(scope="module")
def tiny():
    return raptr.Estimator(TINY / "model.safetensors")


def poses_of(results):
    return [
        [(p.query, p.score, p.joints.tobytes()) for p in r.poses] if r.ok else r.error.kind
        for r in results
    ]


def test_every_dtype_and_layout_gives_the_same_poses(tiny):
    hor, ver = sample_maps(2)
    want = poses_of(tiny.infer(hor, ver, threshold=0.0))
    fortran = (np.asfortranarray(hor), np.asfortranarray(ver))
    strided_hor = np.zeros(hor.shape[:-1] + (hor.shape[-1] * 2,), np.float32)
    strided_hor[..., ::2] = hor
    for h, v in [
        (hor.astype(np.float64), ver.astype(np.float64)),
        fortran,
        (strided_hor[..., ::2], ver),
    ]:
        assert poses_of(tiny.infer(h, v, threshold=0.0)) == want
    # float16: the same poses as float32 of the float16 values.
    h16, v16 = hor.astype(np.float16), ver.astype(np.float16)
    assert poses_of(tiny.infer(h16, v16, threshold=0.0)) == poses_of(
        tiny.infer(h16.astype(np.float32), v16.astype(np.float32), threshold=0.0)
    )
    # One sample [T, D, L] is a batch of one.
    assert poses_of(tiny.infer(hor[0], ver[0], threshold=0.0)) == want[:1]


def test_the_callers_float32_buffer_is_read_in_place():
    hor, _ = sample_maps(2)
    assert raptr._raptr._input_address(hor) == hor.ctypes.data
    fortran = np.asfortranarray(hor)
    assert raptr._raptr._input_address(fortran) == fortran.ctypes.data
    # float64 is converted once: the library reads a copy.
    assert raptr._raptr._input_address(hor.astype(np.float64)) != hor.ctypes.data


def test_a_bad_sample_fails_alone(tiny):
    hor, ver = sample_maps(3)
    want = poses_of(tiny.infer(hor, ver, threshold=0.0))
    hor[1] = np.nan
    results = tiny.infer(hor, ver, threshold=0.0)
    assert results[1].error.kind == "non_finite_input"
    assert "horizontal" in results[1].error.message
    assert not results[1].ok and results[1].poses == []
    got = poses_of(results)
    assert got[0] == want[0] and got[2] == want[2]
    # One dropped (constant) frame fails its sample, naming the frame.
    hor, ver = sample_maps(2)
    ver[0, 2] = 0.0
    results = tiny.infer(hor, ver, threshold=0.0)
    assert results[0].error.kind == "bad_frame" and "frame 2" in results[0].error.message
    assert results[1].ok


def test_stacked_arrays_hold_the_same_poses(tiny):
    hor, ver = sample_maps(3)
    hor[2] = np.nan
    results = tiny.infer(hor, ver, threshold=0.3)
    batch = tiny.infer_arrays(hor, ver, threshold=0.3)
    k = len(tiny.joint_names)
    assert batch.scores.shape == (3, tiny.config["num_queries"])
    assert batch.joints.shape == (3, tiny.config["num_queries"], k, 3)
    for b, r in enumerate(results):
        n = len(r.poses)
        assert batch.valid[b].sum() == n
        np.testing.assert_array_equal(batch.scores[b, :n], [p.score for p in r.poses])
        for j, p in enumerate(r.poses):
            np.testing.assert_array_equal(batch.joints[b, j], p.joints)
        assert np.isnan(batch.scores[b, n:]).all()
        assert (batch.errors[b] is None) == r.ok
    assert batch.errors[2].kind == "non_finite_input"


def test_the_gil_is_released_during_inference(estimator):
    hor, ver = raptr.read_heatmaps(BUNDLED_SAMPLE)
    hor, ver = np.repeat(hor, 16, axis=0), np.repeat(ver, 16, axis=0)
    ticks = 0
    done = threading.Event()

    def count():
        nonlocal ticks
        while not done.is_set():
            ticks += 1

    thread = threading.Thread(target=count)
    thread.start()
    try:
        before = ticks
        estimator.infer(hor, ver)
        during = ticks - before
    finally:
        done.set()
        thread.join()
    # Holding the GIL for the whole call would leave the counter where it was (a switch
    # interval of 5 ms lets it run a few times at most).
    assert during > 10_000, during


def test_four_threads_on_one_estimator_give_identical_results(tiny):
    hor, ver = sample_maps(4)
    want = poses_of(tiny.infer(hor, ver, threshold=0.0))
    got: list = [None] * 4

    def run(i):
        got[i] = [poses_of(tiny.infer(hor, ver, threshold=0.0)) for _ in range(5)]

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(runs == [want] * 5 for runs in got)


def test_reader_batches_equal_the_whole_file(tmp_path):
    hor, ver = sample_maps(5)
    path = tmp_path / "five.npz"
    np.savez(path, hor=hor, ver=ver)
    est = raptr.Estimator(TINY / "model.safetensors")
    whole = raptr.read_heatmaps(path, est)
    reader = raptr.HeatmapReader(path, est, batch_size=2)
    assert len(reader) == 5 and reader.keys == ("hor", "ver")
    batches = list(reader)
    assert [len(h) for h, _ in batches] == [2, 2, 1]
    np.testing.assert_array_equal(np.concatenate([h for h, _ in batches]), whole[0])
    np.testing.assert_array_equal(np.concatenate([v for _, v in batches]), whole[1])


def test_a_stream_window_equals_inference_of_its_frames(tiny):
    hor, ver = sample_maps(1)
    stream = raptr.PoseStream(tiny, threshold=0.0)
    results = [stream.push(i, hor[0, i], ver[0, i]) for i in range(hor.shape[1])]
    assert [r.frame_id for r in results] == [0, 1, 2, 3]
    last = results[-1]
    want = tiny.infer(hor, ver, threshold=0.0)[0]
    assert [(p.query, p.score) for p in last.poses] == [(p.query, p.score) for p in want.poses]
    for p, w in zip(last.poses, want.poses):
        np.testing.assert_array_equal(p.joints, w.joints)
    assert all(p.track is not None for p in last.poses)
    with pytest.raises(raptr.InputError, match="frame id"):
        stream.push(3, hor[0, 0], ver[0, 0])
    stream.reset()
    assert stream.push(3, hor[0, 0], ver[0, 0]).frame_id == 3


def test_the_estimator_says_what_it_runs(tiny):
    assert tiny.kernels in {"avx512", "avx2", "neon", "portable"}
    assert tiny.threads >= 1
    assert tiny.config["num_joints"] == len(tiny.joint_names) == 5
    assert tiny.weights["sha256"] and tiny.weights["dtypes"] == ["f32"]
    assert raptr.Estimator(TINY / "model.safetensors", kernels="portable").kernels == "portable"
    assert raptr.Estimator(TINY / "model.safetensors", threads=1).threads == 1
