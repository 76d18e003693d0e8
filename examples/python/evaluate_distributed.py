"""A dataset evaluated on a local Ray or Dask cluster: the same table as `raptr-infer eval`.

    pip install ./python "ray" "dask[distributed]" tqdm
    python examples/python/evaluate_distributed.py --engine ray [--scenes 64] [--workers 2]

It writes `--scenes` synthetic scenes (seed 9), evaluates them with `raptr.distributed`
(each worker process opens its shard's files and loads the model once), and prints the table;
`raptr-infer synth -n 64 --seed 9 -o s && raptr-infer eval s` prints the same.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import raptr
import raptr.distributed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--engine", choices=["ray", "dask"], default="ray")
    parser.add_argument("--scenes", type=int, default=64)
    parser.add_argument("--seed", type=int, default=9)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--weights", type=Path, help="weight file (default: the bundled demo)")
    parser.add_argument("--dataset", type=Path, help="a dataset folder instead of new scenes")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        path = args.dataset
        if path is None:
            path = Path(tmp) / "scenes"
            raptr.synthesize(path, args.scenes, seed=args.seed)
        t0 = time.perf_counter()
        report = raptr.distributed.evaluate(
            path, args.weights, engine=args.engine, workers=args.workers
        )
        seconds = time.perf_counter() - t0
    print(report.table(), end="")
    samples = report.metrics["frames"]
    print(f"{args.engine}, {args.workers} workers: {samples} samples in {seconds:.1f} s")


if __name__ == "__main__":
    main()
