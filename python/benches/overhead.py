"""The time a Python `Estimator.infer` call spends outside the library's `infer`.

    python python/benches/overhead.py [--preset hiber] [--rounds 200] [--threads 2]

A model of the preset with random weights, one input; each round makes two calls in turn:
`infer` (the whole Python call, timed from Python) and `_timed_infer`, which returns the
seconds the library's own `Estimator::infer` took inside the same binding path. The overhead is
the median whole call minus the median library time, as a share of the median call, at batch
1 and 8. Prints one line per batch with the date, CPU and kernel path.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

import raptr

ROOT = Path(__file__).resolve().parents[2]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str:
    run = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
        check=False,
    )
    return run.stdout.strip() or "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="hiber")
    parser.add_argument("--rounds", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    est = raptr.Estimator.random(ROOT / f"weights/presets/{args.preset}.json", threads=args.threads)
    cfg = est.config
    rng = np.random.default_rng(0)
    print(
        f"{datetime.date.today()}, commit {commit()}, {cpu_name()}, kernels {est.kernels}, "
        f"f32, {est.threads} threads, preset {args.preset}"
    )
    for batch in (1, 8):
        t, (d, w), h = cfg["num_frames"], cfg["hor_shape"], cfg["ver_shape"][1]
        hor = rng.random((batch, t, d, w), dtype=np.float32) + 0.5
        ver = rng.random((batch, t, d, h), dtype=np.float32) + 0.5
        calls, inner = [], []
        rounds = args.rounds if batch == 1 else max(20, args.rounds // 8)
        for _ in range(3):
            est.infer(hor, ver)
        for _ in range(rounds):
            t0 = time.perf_counter()
            est.infer(hor, ver)
            calls.append(time.perf_counter() - t0)
            inner.append(est._timed_infer(hor, ver)[1])
        call, lib = statistics.median(calls), statistics.median(inner)
        print(
            f"batch {batch}: Python call {call * 1e3:.2f} ms (median of {rounds}), library "
            f"infer {lib * 1e3:.2f} ms, outside the library {(call - lib) * 1e6:.0f} us = "
            f"{100 * (call - lib) / call:.2f}% of the call"
        )


if __name__ == "__main__":
    main()
