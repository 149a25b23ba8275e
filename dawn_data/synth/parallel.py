"""Writing a synthetic corpus's logs in parallel.

Rendering dominates a corpus's writing time and every log renders only its own frames, so the logs
are independent jobs: ``map_logs`` runs them in this process and ``workers - 1`` spawned ones (spawned
as conversion's pool is: no fork of a process that may hold codec threads), collects the results in
job order and leaves what a job writes unchanged, so a corpus is byte-identical whatever the workers.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, TypeVar

T = TypeVar("T")
Progress = Callable[[int, int], None]  # (logs done, logs in all)
QUEUED_PER_WORKER = 2  # jobs submitted ahead per pool worker, so that none waits for this process


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # the parallelism is the processes'


def map_logs(
    fn: Callable[..., T],
    jobs: Sequence[tuple[Any, ...]],
    workers: int = 1,
    progress: Progress | None = None,
) -> list[T]:
    """``[fn(*job) for job in jobs]`` with ``workers`` processes at once; fn must be importable (a
    module-level function) and its arguments picklable. The first failure cancels what is queued and
    is raised."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    results: list[Any] = [None] * len(jobs)
    done = 0

    def finished(k: int, value: Any) -> None:
        nonlocal done
        results[k] = value
        done += 1
        if progress is not None:
            progress(done, len(jobs))

    if workers == 1 or len(jobs) < 2:
        for k, job in enumerate(jobs):
            finished(k, fn(*job))
        return results

    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    pool = ProcessPoolExecutor(workers - 1, mp_context=mp.get_context("spawn"), initializer=_worker_init)
    pending: dict[Future, int] = {}
    limit = QUEUED_PER_WORKER * (workers - 1)
    try:
        for k, job in enumerate(jobs):
            for fut in [f for f in pending if f.done()]:
                finished(pending.pop(fut), fut.result())
            if len(pending) < limit and k < len(jobs) - 1:
                pending[pool.submit(fn, *job)] = k
            else:  # this process works too, and takes the last job while the pool finishes
                finished(k, fn(*job))
        while pending:
            ready, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in ready:
                finished(pending.pop(fut), fut.result())
    finally:  # on a failure, what is queued is cancelled
        pool.shutdown(wait=True, cancel_futures=True)
        cv2.setNumThreads(threads)
    return results
