"""Where a sweep's chunks run: this process, a process pool, or any executor (dask).

A sweep (``ehs-rt tune``, ``ehs-rt reproduce --robustness``, the next one) cuts its work into
self-contained, picklable chunks (:func:`split`, with the config made :func:`portable`) and
hands a function of one chunk to :func:`execute`, which runs it on the dask.distributed
scheduler of ``--executor dask://HOST:PORT`` (``pip install 'ehs-rt[dask]'``), else on
``--workers`` processes (default: every usable CPU; 1: this process). Results come back in
chunk order, so they do not depend on where or in how many chunks they ran.
"""

from __future__ import annotations

import math
import os
import resource
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import replace
from typing import Any

from ehs_rt.config.schema import Config
from ehs_rt.progress import Progress
from ehs_rt.sim.offline import simulate

DASK_HINT = "pip install 'ehs-rt[dask]'"
CHUNKS_PER_WORKER = 8  # enough chunks for a steady progress bar and load balance


def usable_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def cpu_seconds() -> float:
    """CPU time of this process and of its children that have ended (pool workers count once
    the pool has shut down)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def split(items: Sequence, workers: int, chunks_per_worker: int = CHUNKS_PER_WORKER
          ) -> list[list]:
    """``items`` cut into consecutive chunks, about ``chunks_per_worker`` per worker."""
    if not items:
        return []
    size = max(1, math.ceil(len(items) / (max(1, workers) * chunks_per_worker)))
    return [list(items[i:i + size]) for i in range(0, len(items), size)]


def warm_worker(config: Config, case: str) -> None:
    """Compile the closed loop, or load it from numba's disk cache, before the first chunk.
    (A forked worker inherits the parent's compiled code and returns at once.)"""
    simulate(config, case, "pid", duration_s=config.period_s)


def run_chunks(fn: Callable[[Any], list], chunks: Sequence, *, workers: int = 1,
               executor: Executor | None = None, progress: Progress | None = None,
               warm: tuple = ()) -> list:
    """``fn(chunk)`` for every chunk, the results concatenated in chunk order.

    ``executor`` (any concurrent.futures executor: threads, dask's ``Client.get_executor()``)
    runs them if given; else ``workers`` > 1 a process pool whose workers first call
    ``warm_worker(*warm)``; else this process, one chunk after the other.
    """
    results: list[list | None] = [None] * len(chunks)

    def collect(futures: dict) -> None:
        for future in as_completed(futures):
            j = futures[future]
            results[j] = future.result()
            if progress is not None:
                progress.advance(len(chunks[j]))

    if executor is not None:
        collect({executor.submit(fn, chunk): j for j, chunk in enumerate(chunks)})
    elif workers > 1 and len(chunks) > 1:
        with ProcessPoolExecutor(max_workers=min(workers, len(chunks)),
                                 initializer=warm_worker if warm else None,
                                 initargs=warm) as pool:
            futures = {pool.submit(fn, chunk): j for j, chunk in enumerate(chunks)}
            try:
                collect(futures)
            except BaseException:
                for future in futures:
                    future.cancel()
                raise
    else:
        for j, chunk in enumerate(chunks):
            results[j] = fn(chunk)
            if progress is not None:
                progress.advance(len(chunk))
    return [item for part in results for item in part]


def portable(config: Config) -> Config:
    """The config with its cases as a plain dict, so that it pickles (a mappingproxy does not)
    and can travel to a worker process or another machine."""
    return replace(config, cases=dict(config.cases))


def open_executor(spec: str) -> tuple[Any, Executor]:
    """(client, executor) for ``dask://HOST:PORT``: a dask.distributed scheduler."""
    if not spec.startswith("dask://") or len(spec) <= len("dask://"):
        raise ValueError(f"--executor takes dask://HOST:PORT (a dask.distributed scheduler), "
                         f"got {spec!r}")
    try:  # distributed is the optional 'dask' extra: imported only for a dask:// spec
        from distributed import Client
    except ImportError:
        raise ValueError(f"--executor {spec} needs dask.distributed, which is not installed: "
                         f"{DASK_HINT}") from None
    address = spec[len("dask://"):]
    if "://" not in address:
        address = "tcp://" + address
    client = Client(address, timeout="30s")
    return client, client.get_executor()


def execute(fn: Callable[[Any], list], make_chunks: Callable[[int], list], *,
            workers: int | None, executor_spec: str | None = None,
            progress: Progress | None = None, warm: tuple = ()) -> list:
    """Run ``fn`` over ``make_chunks(slots)`` where the options say: on the dask scheduler
    of ``executor_spec`` (slots: its worker threads), else on ``workers`` processes (default:
    every usable CPU; 1: this process)."""
    if executor_spec:
        client, executor = open_executor(executor_spec)
        try:
            slots = sum(client.nthreads().values()) or 1
            return run_chunks(fn, make_chunks(slots), executor=executor, progress=progress)
        finally:
            client.close()
    workers = usable_cpus() if workers is None else workers
    if workers < 1:
        raise ValueError(f"--workers takes a number >= 1, got {workers}")
    return run_chunks(fn, make_chunks(workers), workers=workers, progress=progress, warm=warm)

