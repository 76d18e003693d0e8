"""Whole datasets on a distributed engine: Ray or Dask, on one machine or a cluster.

>>> report = raptr.distributed.evaluate("mmvr/", "model.safetensors", engine="ray", workers=8)
>>> print(report.table())

The driver plans shards from the dataset's sample list (the library's shard definition:
every n-th sample) and ships only paths: each worker process opens its shard's files itself
(a shared file system, as on every cluster), loads its estimator once (cached in the process,
with its own pool of ``threads_per_worker`` threads) and returns its shard's report. The
reports are merged with the identity and shard checks of ``EvalReport.merge``, so the result
equals a single-process ``raptr.evaluate`` (counts exact, sums within 1e-12 relative).

A shard whose task raises, or whose worker process dies, is retried by the engine itself (Ray's
``max_retries``, Dask's ``retries`` and allowed failures); one that still fails after
``max_retries`` retries fails the run with its error, naming the shard.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import raptr

__all__ = ["evaluate", "ShardFailed"]

# Each worker process's estimators, by what loads them: loaded once per process.
_ESTIMATORS: dict[tuple[Any, ...], raptr.Estimator] = {}


class ShardFailed(raptr.RaptrError):
    """A shard failed after the engine's retries; the message names it and its error."""


@dataclass(frozen=True)
class _Task:
    """What one worker needs for one shard: paths and settings, never heatmaps."""

    dataset: str
    split: str | None
    weights: str | None
    calib: str | None
    index: int
    count: int
    threads: int
    batch_size: int
    skip_bad: bool
    predictions: str | None
    infer_options: dict[str, Any] = field(default_factory=dict)
    # Tests: (shard index, "raise" or "kill", marker file): the shard's first attempt fails.
    fault: tuple[int, str, str] | None = None


def _estimator(task: _Task) -> raptr.Estimator:
    key = (task.weights, task.calib, task.threads)
    if key not in _ESTIMATORS:
        _ESTIMATORS[key] = raptr.Estimator(task.weights, task.calib, threads=task.threads)
    return _ESTIMATORS[key]


def _inject_fault(task: _Task) -> None:
    if task.fault is None or task.fault[0] != task.index:
        return
    _, how, marker = task.fault
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return  # a retry: the first attempt already failed
    os.close(fd)
    if how == "kill":
        os._exit(17)
    raise RuntimeError(f"injected failure of shard {task.index}/{task.count}")


def _run_shard(task: _Task) -> str:
    """One shard in a worker process: its report as JSON."""
    _inject_fault(task)
    estimator = _estimator(task)
    dataset = raptr.open_dataset(task.dataset, task.split, estimator=estimator)
    report = raptr.evaluate(
        dataset,
        estimator,
        shard=(task.index, task.count),
        batch_size=task.batch_size,
        skip_bad=task.skip_bad,
        save_predictions=task.predictions,
        calib=task.calib,
        **task.infer_options,
    )
    return report.to_json()


class _Progress:
    """A bar over samples (tqdm, when installed and wanted)."""

    def __init__(self, total: int, show: bool):
        self.bar = None
        if show:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, unit="sample", file=sys.stderr)
            except ImportError:
                pass

    def add(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_ray(tasks: list[_Task], sizes: list[int], workers: int, max_retries: int,
             progress: _Progress, address: str | None) -> list[str]:
    import ray

    started = not ray.is_initialized()
    if started:
        # Logical CPUs declared: one task a worker, and nothing else waits for a CPU.
        local: dict[str, Any] = (
            {} if address else {"num_cpus": workers, "_node_ip_address": "127.0.0.1"}
        )
        ray.init(address=address, include_dashboard=False, log_to_driver=False, **local)
    try:
        run = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=True)(_run_shard)
        refs = {run.remote(t): i for i, t in enumerate(tasks)}

        def finished() -> Iterator[tuple[int, Callable[[], str]]]:
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                yield refs[done[0]], lambda: ray.get(done[0])

        return _gather(finished(), tasks, sizes, max_retries, progress)
    finally:
        if started:
            ray.shutdown()


def _run_dask(tasks: list[_Task], sizes: list[int], workers: int, max_retries: int,
              progress: _Progress, client: Any) -> list[str]:
    import dask
    from distributed import Client, LocalCluster, as_completed

    own = client is None
    with dask.config.set({"distributed.scheduler.allowed-failures": max_retries}):
        if own:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
        try:
            futures = {
                client.submit(_run_shard, t, retries=max_retries, pure=False,
                              key=f"raptr-shard-{t.index}-of-{t.count}"): i
                for i, t in enumerate(tasks)
            }
            finished = ((futures[f], f.result) for f in as_completed(futures))
            return _gather(finished, tasks, sizes, max_retries, progress)
        finally:
            if own:
                client.close()
                cluster.close()


def _gather(finished: Iterable[tuple[int, Callable[[], str]]], tasks: list[_Task],
            sizes: list[int], retries: int, progress: _Progress) -> list[str]:
    """The shards' reports in task order, from (task index, fetch its result) as tasks end;
    a task that failed after the engine's retries fails the run, naming its shard."""
    results: list[str | None] = [None] * len(tasks)
    for i, fetch in finished:
        try:
            results[i] = fetch()
        except Exception as e:
            task = tasks[i]
            raise ShardFailed(
                f"shard {task.index}/{task.count} failed after {retries} retries: {e}"
            ) from e
        progress.add(sizes[i])
    return [r for r in results if r is not None]


def _gather_predictions(parts: list[Path], sizes: list[int], out: Path) -> None:
    """The shards' saved predictions as one JSON-lines file in the dataset's sample order
    (shard i holds samples i, i + n, ...), with the header once; written whole or not at all,
    a line at a time (memory: one line, whatever the dataset's size)."""
    for part, size in zip(parts, sizes):
        with part.open() as f:
            count = sum(1 for _ in f) - 1
        if count != size:
            raise raptr.EvaluationError(f"{part}: {count} saved samples, the shard has {size}")
    staged = out.with_name(f".{out.name}.partial-{os.getpid()}")
    with ExitStack() as files:
        readers = [files.enter_context(p.open()) for p in parts]
        headers = [r.readline() for r in readers]
        with staged.open("w") as w:
            w.write(headers[0])
            for position in range(sum(sizes)):
                w.write(readers[position % len(readers)].readline())
    staged.replace(out)


def evaluate(
    dataset_path: str | os.PathLike[str],
    weights_path: str | os.PathLike[str] | None = None,
    *,
    calib: str | os.PathLike[str] | None = None,
    split: str | os.PathLike[str] | None = None,
    engine: str = "ray",
    workers: int = 2,
    threads_per_worker: int = 1,
    shards: int | None = None,
    batch_size: int = 8,
    save_predictions: str | os.PathLike[str] | None = None,
    skip_bad: bool = False,
    max_retries: int = 2,
    progress: bool = True,
    cluster: Any = None,
    _fault: tuple[int, str, str] | None = None,
    **infer_options: Any,
) -> raptr.EvalReport:
    """Evaluates the model at `weights_path` (None: the bundled demo) on the dataset at
    `dataset_path` with `engine` (``"ray"`` or ``"dask"``) over `workers` processes of
    `threads_per_worker` threads, in `shards` shards (None: 4 per worker), and returns the
    merged `EvalReport`, equal to ``raptr.evaluate``'s. `infer_options` are ``evaluate``'s
    (``threshold``, ``max_people``, ``max_non_finite``). `cluster`: an existing cluster to run
    on (a Ray address, or a Dask ``Client``); None starts a local one and stops it after.
    `progress` shows a bar over samples (tqdm) and lists the failed samples on stderr.
    """
    if engine not in ("ray", "dask"):
        raise raptr.OptionsError(f'engine {engine!r}: "ray" or "dask"')
    if workers < 1 or threads_per_worker < 1 or max_retries < 0:
        raise raptr.OptionsError("workers and threads_per_worker must be at least 1, "
                                 "max_retries at least 0")
    unknown = set(infer_options) - {"threshold", "max_people", "max_non_finite"}
    if unknown:
        raise raptr.OptionsError(f"unknown options {sorted(unknown)}: evaluate takes threshold, "
                                 "max_people and max_non_finite")
    if shards is not None and shards < 1:
        raise raptr.OptionsError(f"shards {shards} must be at least 1")
    path = str(Path(dataset_path).resolve())
    # The plan: the library's shards of the dataset's sample list (read once, here); no more
    # shards than samples, so that none is empty.
    planned = raptr.open_dataset(path, None if split is None else str(split))
    count = max(1, min(shards if shards is not None else 4 * workers, len(planned)))
    sizes = [len(planned.shard_names((i, count))) for i in range(count)]
    out = None if save_predictions is None else Path(save_predictions).resolve()
    staging = tempfile.mkdtemp(prefix=".raptr-shards-", dir=out.parent) if out else None
    parts = [Path(staging, f"shard-{i}-of-{count}.jsonl") if staging else None
             for i in range(count)]
    resolve = (lambda p: None if p is None else str(Path(p).resolve()))  # noqa: E731
    tasks = [
        _Task(path, resolve(split), resolve(weights_path), resolve(calib), i, count,
              threads_per_worker, batch_size, skip_bad, None if part is None else str(part),
              dict(infer_options), _fault)
        for i, part in enumerate(parts)
    ]
    bar = _Progress(sum(sizes), progress)
    try:
        if engine == "ray":
            reports = _run_ray(tasks, sizes, workers, max_retries, bar, cluster)
        else:
            reports = _run_dask(tasks, sizes, workers, max_retries, bar, cluster)
        merged = raptr.EvalReport.merge([raptr.EvalReport.from_json(r) for r in reports])
        if out is not None:
            _gather_predictions([p for p in parts if p is not None], sizes, out)
    finally:
        bar.close()
        if staging is not None:
            # Also a killed attempt's partial file.
            for name in os.listdir(staging):
                os.unlink(os.path.join(staging, name))
            os.rmdir(staging)
    if progress and merged.failed:
        print(f"raptr: {len(merged.failed)} samples failed and were left out:", file=sys.stderr)
        for sample, kind, message in merged.failed:
            print(f"  {sample}: {kind}: {message}", file=sys.stderr)
    return merged
