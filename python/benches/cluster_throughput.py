"""Throughput of raptr.distributed on this machine, and MMVR's full evaluation projected.

    python python/benches/cluster_throughput.py [--scenes 64] [--engines ray dask]

Measures, on `--scenes` synthetic scenes of the bundled demo model (seed 9):
- the plain library (`raptr.evaluate` in this process, 1 thread): samples/s;
- each engine with 1 and 2 workers of 1 thread, on `--scenes` and on a quarter of them: wall
  time and samples/s, the steady rate (the slope between the two, so that start-up cancels),
  the start-up, and (1 worker) its overhead per sample against the plain library;
- the per-core rate of a model of MMVR's size (the `mmvr` preset, random weights, 1 thread)
  and the time a sample's read takes; the merge time per shard report.
Then projects (labelled so) MMVR's 345,000 samples on 2, 64 and 512 cores from those rates.
Prints the date, commit and CPU first.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import tempfile
import time
from pathlib import Path

import raptr
import raptr.distributed

ROOT = Path(__file__).resolve().parents[2]
MMVR_SAMPLES = 345_000


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def commit() -> str:
    run = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True, check=False)
    return run.stdout.strip() or "unknown"


def wall(run) -> float:
    t0 = time.perf_counter()
    run()
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=64)
    parser.add_argument("--engines", nargs="+", default=["ray", "dask"])
    args = parser.parse_args()
    est = raptr.Estimator(threads=1)
    print(f"{datetime.date.today()}, commit {commit()}, {cpu_name()}, kernels {est.kernels}, f32")
    with tempfile.TemporaryDirectory() as tmp:
        scenes = Path(tmp, "scenes")
        raptr.synthesize(scenes, args.scenes, seed=9)
        dataset = raptr.open_dataset(scenes)
        plain = wall(lambda: raptr.evaluate(dataset, est))
        n = args.scenes
        small = Path(tmp, "small")
        m = n // 4
        raptr.synthesize(small, m, seed=9)
        print(f"plain library, 1 thread: {n} samples in {plain:.2f} s = {n / plain:.1f} samples/s")
        for engine in args.engines:
            for workers in (1, 2):
                run = lambda path: raptr.distributed.evaluate(  # noqa: E731
                    path, engine=engine, workers=workers, progress=False)
                t_small, t_all = wall(lambda: run(small)), wall(lambda: run(scenes))
                # The slope between the two sizes: start-up (cluster, loads) cancels out.
                steady = (n - m) / (t_all - t_small)
                start = t_small - m / steady
                line = (f"{engine}, {workers} worker(s) x 1 thread: {n} samples in {t_all:.2f} s "
                        f"= {n / t_all:.1f} samples/s with start-up; steady {steady:.1f} "
                        f"samples/s, start-up {start:.1f} s")
                if workers == 1:
                    overhead = 1 / steady - plain / n
                    line += f"; {1e3 * overhead:+.2f} ms a sample against the plain library"
                print(line)

        # A model of MMVR's size, one thread: the per-core rate and the read time.
        big = raptr.Estimator.random(ROOT / "weights/presets/mmvr.json", threads=1)
        mmvr = Path(tmp, "mmvr")
        raptr.synthesize(mmvr, 8, seed=9, estimator=big)
        mmvr_set = raptr.open_dataset(mmvr, estimator=big)
        read = wall(lambda: [mmvr_set[i] for i in range(len(mmvr_set))]) / len(mmvr_set)
        per_core = len(mmvr_set) / wall(lambda: raptr.evaluate(mmvr_set, big))
        parts = [raptr.evaluate(dataset, est, shard=(i, n)) for i in range(n)]
        merge = wall(lambda: raptr.EvalReport.merge(parts)) / n
        print(f"mmvr preset, 1 thread: {per_core:.2f} samples/s a core; a sample's read "
              f"{1e3 * read:.1f} ms; merge {1e3 * merge:.2f} ms a shard report")
        print(f"projected, not measured: MMVR's {MMVR_SAMPLES} samples, 4 shards a core")
        for cores in (2, 64, 512):
            compute = MMVR_SAMPLES / (cores * per_core)
            total = compute + 4 * cores * merge
            print(f"  {cores} cores: {total / 3600:.2f} h ({compute:.0f} s of inference and "
                  f"reads, {4 * cores * merge:.2f} s of merging; start-up not included)")
        print(json.dumps({"plain_samples_per_s": n / plain, "mmvr_per_core": per_core}))


if __name__ == "__main__":
    main()
