"""In a Python process: fork, Ctrl-C."""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading

import numpy as np
import pytest

import raptr
from conftest import TINY

WEIGHTS = TINY / "model.safetensors"


def maps():
    golden = np.load(TINY / "golden.npz")
    return golden["input.hor"], golden["input.ver"]


def use_parents(est, queue):
    hor, ver = maps()
    try:
        est.infer(hor, ver)
        queue.put("no error")
    except raptr.ForkError as e:
        queue.put(f"ForkError: {e}")


def make_own(queue):
    hor, ver = maps()
    est = raptr.Estimator(WEIGHTS)
    queue.put([p.score for p in est.infer(hor, ver, threshold=0.0)[0].poses])


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")
def test_a_forked_child_gets_a_clear_error_or_works():
    est = raptr.Estimator(WEIGHTS)
    hor, ver = maps()
    want = [p.score for p in est.infer(hor, ver, threshold=0.0)[0].poses]
    ctx = multiprocessing.get_context("fork")
    for target, args in [(use_parents, (est,)), (make_own, ())]:
        queue = ctx.Queue()
        child = ctx.Process(target=target, args=(*args, queue))
        child.start()
        child.join(timeout=60)
        if child.exitcode is None:
            child.kill()
        assert child.exitcode == 0, f"{target.__name__} hung or crashed"
        got = queue.get(timeout=5)
        if target is use_parents:
            assert got.startswith("ForkError") and "before a fork" in got
        else:
            assert got == want


def test_ctrl_c_interrupts_an_evaluation_within_a_batch(tmp_path):
    raptr.synthesize(tmp_path / "scenes", 48, seed=2)
    dataset = raptr.open_dataset(tmp_path / "scenes")
    est = raptr.Estimator(threads=1)
    seen = []
    # Ctrl-C once the first batch is done, from another thread, while the engine works on the
    # next ones with the GIL released (whatever the machine's speed, unlike a fixed delay).
    begun, ended = threading.Event(), threading.Event()

    def ctrl_c():
        if begun.wait(30) and not ended.is_set():
            os.kill(os.getpid(), signal.SIGINT)

    def progress(done, total):
        seen.append(done)
        begun.set()

    # Python's own Ctrl-C handler, whatever this process inherited (a shell's background job
    # starts with SIGINT ignored, and Python then keeps it ignored).
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    killer = threading.Thread(target=ctrl_c)
    killer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            raptr.evaluate(dataset, est, batch_size=2, progress=progress)
    finally:
        ended.set()
        begun.set()
        killer.join()
        signal.signal(signal.SIGINT, inherited)
    assert seen and seen[-1] < len(dataset)
