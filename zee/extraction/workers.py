"""An extraction's searches (path stops, pairs, sets) spread over worker processes forked from the extracting one.

Each is done on its own: the searches' caches (certificates, verdicts, mesh depths) save queries but change no
decision, so splitting the work changes nothing in the catalog. Forked workers inherit the hand model and the
search as loaded, so they start at once; coal and Pinocchio hold the GIL, which rules out threads.

Fork only from a process without threads the children could need: fork copies the calling thread alone, and a
lock another thread holds stays held in the child. The CLI has none (its progress bar draws without a refresh
thread); a Zenoh session's threads are such, so services extract with one worker.
"""

from __future__ import annotations

import heapq
import itertools
import multiprocessing
import os
import queue
import signal
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from functools import partial
from types import TracebackType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # not imported with the CLI for the CPU count: it loads Pinocchio and coal
    from zee.extraction.pinch import PinchSearch

Job = tuple[Callable[["PinchSearch", Any], Any], Any]  # a task and what it works on: task(search, item)

_inherited: PinchSearch | None = None  # the search a forked worker finds


def available_cpus() -> int:
    """CPUs this process may run on (its affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _run(job: Job) -> tuple[Any, int, float]:
    """In a worker: the job on the inherited search, with the queries and CPU seconds it took."""
    task, item = job
    assert _inherited is not None
    queries, cpu = _inherited.queries, time.process_time()
    result = task(_inherited, item)
    return result, _inherited.queries - queries, time.process_time() - cpu


def _ignore_interrupts() -> None:
    """Ctrl-C reaches the whole process group: the extracting process stops the workers, which stay quiet.
    A worker is forked with SIGINT blocked (`Workers._fork`), so one sent before this is dropped too."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


class Workers:
    """Runs search tasks in up to `count` forked processes (in this one when `count` is 1, or a run has one job to
    start from), as a context manager: the workers are forked at the first run that can use them."""

    def __init__(self, search: PinchSearch, count: int = 1) -> None:
        if count < 1:
            raise ValueError(f"{count} workers: at least one is needed")
        self.search, self.count = search, count
        self.queries = 0  # made in the workers (this process's are in search.queries)
        self.cpu_s = 0.0  # CPU seconds spent in the workers
        self._pool: ProcessPoolExecutor | None = None
        self._capacity = 1  # jobs handed out at once: one per worker

    def __enter__(self) -> Workers:
        return self

    def _fork(self, count: int) -> None:
        global _inherited
        _inherited = self.search  # set before the fork: the workers inherit it
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})  # held back here, not lost
        try:
            self._pool = ProcessPoolExecutor(count, multiprocessing.get_context("fork"), _ignore_interrupts)
            self._capacity = count
            self._pool.submit(os.getpid)  # forks every worker now (a fork pool starts them all at once)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        global _inherited
        if self._pool is not None:
            if kind is not None:  # Ctrl-C or a failed task: nothing the workers are doing is wanted any more
                for process in getattr(self._pool, "_processes", {}).values():  # public from Python 3.14 only
                    process.terminate()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool, self._capacity, _inherited = None, 1, None

    def run(self, jobs: Iterable[Job], follow: Callable[[Job, Any], Iterable[Job]],
            order: Callable[[Job], Any]) -> None:
        """Run each job `(task, item)` as `task(search, item)`, then `follow(job, result)`, in this process: the
        jobs it returns (those the result makes ready) join the rest. A free worker takes the first waiting job
        by `order`; no more jobs are handed out than there are workers, so one made ready later can go first."""
        jobs = list(jobs)
        if self._pool is None and min(self.count, len(jobs)) > 1 and "fork" in multiprocessing.get_all_start_methods():
            self._fork(min(self.count, len(jobs)))  # (no fork on Windows: in this process there)
        waiting: list[tuple[Any, int, Job]] = []  # a heap by order (then by arrival: jobs are not comparable)
        arrived = itertools.count()
        for job in jobs:
            heapq.heappush(waiting, (order(job), next(arrived), job))
        running = 0
        ended: queue.SimpleQueue[tuple[Job, Any]] = queue.SimpleQueue()  # a result, or a worker's Future
        while waiting or running:
            while waiting and running < self._capacity:
                job = heapq.heappop(waiting)[2]
                running += 1
                if self._pool is None:
                    ended.put((job, job[0](self.search, job[1])))
                else:  # a worker that dies fails its future (BrokenProcessPool): never a wait for ever
                    self._pool.submit(_run, job).add_done_callback(partial(self._ended, ended, job))
            job, result = ended.get()
            running -= 1
            if isinstance(result, Future):
                result, queries, cpu = result.result()  # raises what the task raised
                self.queries += queries
                self.cpu_s += cpu
            for ready in follow(job, result):
                heapq.heappush(waiting, (order(ready), next(arrived), ready))

    @staticmethod
    def _ended(ended: queue.SimpleQueue[tuple[Job, Any]], job: Job, future: Future[tuple[Any, int, float]]) -> None:
        ended.put((job, future))
