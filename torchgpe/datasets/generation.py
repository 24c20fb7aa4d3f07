"""Batched, scale-out dataset generation: one map of independent simulation tasks.

Simulated datasets are independent given their inputs (the grasp offset, the spec), which
are drawn up front from a seeded stream, so the tasks may run anywhere in any order and
the result is the same, bit for bit, under the same seed. :func:`map_tasks` runs them:

- ``"serial"``: in this process;
- ``"process"``: a local ``concurrent.futures.ProcessPoolExecutor`` (the platform's start
  method, as ``torch.utils.data.DataLoader``; its workers run torch on one thread);
- ``"ray"``: as Ray tasks (``pip install torchgpe[ray]``), on the cluster ``ray.init``
  connected to, or a local one that Ray starts;
- any ``concurrent.futures.Executor`` the caller owns (for example one of
  ``dask.distributed``'s or ``mpi4py.futures``').

Tasks go out in chunks (several datasets per task), so that a task's overhead (pickling,
scheduling: milliseconds) stays small against its simulation (0.1-0.2 s per peg dataset).
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import os
from typing import Any, Callable, Sequence

from .._optional import require

__all__ = ["map_tasks", "chunks", "EXECUTORS"]

EXECUTORS = ("serial", "process", "ray")


def chunks(n: int, size: int) -> list[range]:
    """``range``\\ s of at most ``size`` consecutive indices covering ``range(n)``."""
    return [range(i, min(i + size, n)) for i in range(0, n, size)]


def _check_executor(executor) -> None:
    if isinstance(executor, cf.Executor):
        return
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS} or a "
                         f"concurrent.futures.Executor, got {executor!r}")


def _progress(total: int, desc: str | None, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False)


def map_tasks(fn: Callable, args: Sequence[tuple], *, executor="process",
              max_workers: int | None = None, progress: bool = False,
              desc: str | None = None, weights: Sequence[int] | None = None) -> list[Any]:
    """``[fn(*a) for a in args]``, run by ``executor`` (see the module docstring).

    Args:
        fn: a module-level (picklable) function.
        args: one argument tuple per task.
        executor: ``"serial"``, ``"process"``, ``"ray"`` or a ``concurrent.futures.Executor``.
        max_workers: workers of the ``"process"`` pool (default: ``os.cpu_count()``, at
            most the number of tasks).
        progress: a tqdm bar, advanced by ``weights[i]`` (default 1) as task ``i`` ends.
        desc: the bar's label.

    Returns the results in the order of ``args``.
    """
    _check_executor(executor)
    if not callable(fn):
        raise TypeError(f"fn must be callable, got {type(fn).__name__}")
    if max_workers is not None and not (isinstance(max_workers, int)
                                        and not isinstance(max_workers, bool)
                                        and max_workers >= 1):
        raise ValueError(f"max_workers must be a positive integer, got {max_workers!r}")
    args = list(args)
    weights = [1] * len(args) if weights is None else list(weights)
    if len(weights) != len(args):
        raise ValueError(f"weights must have one entry per task ({len(args)}), got "
                         f"{len(weights)}")
    if not all(isinstance(w, (int, float)) and not isinstance(w, bool) and w >= 0
               for w in weights):
        raise ValueError("weights must be numbers >= 0")
    bar = _progress(sum(weights), desc, progress)
    results: list[Any] = [None] * len(args)
    try:
        if executor == "serial" or not args:
            for i, a in enumerate(args):
                results[i] = fn(*a)
                if bar is not None:
                    bar.update(weights[i])
        elif executor == "ray":
            _run_ray(fn, args, results, weights, bar)
        else:
            own = not isinstance(executor, cf.Executor)
            if own:
                workers = min(max_workers or os.cpu_count() or 1, len(args))
                executor = cf.ProcessPoolExecutor(workers, initializer=_one_thread)
            try:
                futures = {executor.submit(fn, *a): i for i, a in enumerate(args)}
                for fut in cf.as_completed(futures):
                    i = futures[fut]
                    results[i] = fut.result()
                    if bar is not None:
                        bar.update(weights[i])
            finally:
                if own:
                    executor.shutdown(cancel_futures=True)
    finally:
        if bar is not None:
            bar.close()
    return results


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _run_ray(fn, args, results, weights, bar) -> None:
    try:
        ray = require("ray", "executor='ray'")
    except ImportError:
        raise ImportError("executor='ray' needs Ray: pip install 'torchgpe[ray]'") from None
    remote = ray.remote(fn)
    refs = [remote.remote(*a) for a in args]
    index = {ref: i for i, ref in enumerate(refs)}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            i = index[ref]
            results[i] = ray.get(ref)
            if bar is not None:
                bar.update(weights[i])


def default_chunk(n: int, workers: int) -> int:
    """Chunk size for ``n`` datasets over ``workers``: about four chunks per worker, at
    most 64 datasets each."""
    return max(1, min(64, math.ceil(n / (4 * max(1, workers)))))
