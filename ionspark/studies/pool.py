"""Running a study's independent tasks: in this process, or on a pool of worker processes.

Every study here (optimal spark, operating range) is a list of tasks whose results do
not depend on one another; they come back in the list's order whatever order the
workers finish in, so a study's result is the same on one process or many.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


def default_jobs() -> int:
    """The CPUs this process may run on (its affinity, where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def run_in_order(worker: Callable[[T], R], todo: Sequence[T], jobs: int,
                 on_done: Callable[[int, int, R], None] | None = None,
                 pool: Callable[[int], Executor] | None = None) -> list[R]:
    """``[worker(t) for t in todo]``, on ``jobs`` processes (1, or a single task: in this
    one). ``on_done(index, finished_so_far, result)`` after each task, in finishing order;
    ``pool(workers)`` builds the executor (default: a plain process pool)."""
    results: list[R | None] = [None] * len(todo)
    if jobs <= 1 or len(todo) <= 1:
        for i, task in enumerate(todo):
            results[i] = worker(task)
            if on_done:
                on_done(i, i + 1, results[i])
        return results  # type: ignore[return-value]
    make = pool or (lambda n: ProcessPoolExecutor(max_workers=n))
    with make(min(jobs, len(todo))) as executor:
        futures = {executor.submit(worker, task): i for i, task in enumerate(todo)}
        for n, fut in enumerate(as_completed(futures), 1):
            i = futures[fut]
            results[i] = fut.result()
            if on_done:
                on_done(i, n, results[i])
    return results  # type: ignore[return-value]
