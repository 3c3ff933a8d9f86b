"""Executors: run a list of independent tasks and return their results in order.

A :class:`Task` is a module-level function plus keyword arguments (picklable), called as
``function(**kwargs, progress=callback)``; the function reports frames done through ``progress``.

- :class:`LocalExecutor` runs the tasks in this process (``jobs=1``) or in ``jobs`` worker
  processes (spawned, one BLAS thread each so the workers do not oversubscribe the cores), with
  frame-level progress sent back through a queue.
- :class:`DaskExecutor` submits them to an existing Dask cluster (``dask://host:port``); the
  ``dask.distributed`` extra is imported only then. Progress advances task by task.

Results never depend on the executor: every task carries its own seed and runs with one BLAS
thread (:data:`TASK_BLAS_THREADS`) wherever it runs, so the same seed gives bit-identical numbers
in-process, in local workers and on Dask (BLAS reductions round differently per thread count).
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from experiments.progress import ProgressBar

PROGRESS_INTERVAL = 0.25
"""Seconds between progress messages from a worker process."""
TASK_BLAS_THREADS = 1
"""BLAS threads of every task: parallelism comes from running tasks side by side."""


@dataclass(frozen=True)
class Task:
    """One independent run: ``function(**kwargs, progress=callback)``.

    ``frames`` is the work it will report (for the progress bar), ``label`` names it in errors.
    """

    function: Callable[..., Any]
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    frames: int = 1
    label: str = ""


@dataclass(frozen=True)
class Completed:
    """A task's return value and the wall time it took in its worker, seconds."""

    result: Any
    seconds: float


class TaskError(RuntimeError):
    """A task raised; the message names it, the cause is chained."""


def _timed_call(function, kwargs, progress) -> Completed:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(TASK_BLAS_THREADS):
        start = time.perf_counter()
        result = function(**kwargs, progress=progress)
        return Completed(result, time.perf_counter() - start)


def _ignore_progress(frames: int) -> None:
    """Progress callback where nobody listens (Dask workers)."""


def available_cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


# --- worker-process side of the local pool -------------------------------------------------
_worker_queue = None


def _init_worker(progress_queue) -> None:
    global _worker_queue
    _worker_queue = progress_queue


class _QueueProgress:
    """Batches a worker's progress calls into one queue message every PROGRESS_INTERVAL s."""

    def __init__(self, index: int):
        self.index, self.pending, self.last = index, 0, time.monotonic()

    def __call__(self, frames: int) -> None:
        self.pending += int(frames)
        now = time.monotonic()
        if now - self.last >= PROGRESS_INTERVAL:
            _worker_queue.put((self.index, self.pending))
            self.pending, self.last = 0, now


def _run_in_worker(index: int, function, kwargs) -> Completed:
    return _timed_call(function, kwargs, _QueueProgress(index))


# --- executors -----------------------------------------------------------------------------
class LocalExecutor:
    """Run tasks here (``jobs=1``) or in ``jobs`` spawned worker processes."""

    def __init__(self, jobs: int | None = None):
        jobs = available_cores() if jobs is None else jobs
        if not isinstance(jobs, int) or jobs < 1:
            raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
        self.jobs = jobs

    def describe(self) -> str:
        return "in-process" if self.jobs == 1 else f"{self.jobs} local worker processes"

    def run(self, tasks: list[Task], bar: ProgressBar) -> list[Completed]:
        """Results in task order; the first failure cancels the rest and raises :class:`TaskError`."""
        if self.jobs == 1 or len(tasks) == 1:
            return [self._run_here(task, bar) for task in tasks]
        return self._run_pool(tasks, bar)

    @staticmethod
    def _run_here(task: Task, bar: ProgressBar) -> Completed:
        start = bar.done
        try:
            done = _timed_call(task.function, task.kwargs, bar.advance)
        except Exception as exc:
            raise TaskError(f"task {task.label or task.function.__name__} failed: {exc}") from exc
        bar.advance(task.frames - (bar.done - start))
        return done

    def _run_pool(self, tasks: list[Task], bar: ProgressBar) -> list[Completed]:
        context = multiprocessing.get_context("spawn")
        progress_queue = context.Queue()
        reported = [0] * len(tasks)
        results: list[Completed | None] = [None] * len(tasks)

        def drain():
            while True:
                try:
                    index, frames = progress_queue.get_nowait()
                except queue.Empty:
                    return
                frames = min(frames, tasks[index].frames - reported[index])
                reported[index] += frames
                bar.advance(frames)

        with ProcessPoolExecutor(max_workers=min(self.jobs, len(tasks)), mp_context=context,
                                 initializer=_init_worker, initargs=(progress_queue,)) as pool:
            futures = {pool.submit(_run_in_worker, i, t.function, t.kwargs): i for i, t in enumerate(tasks)}
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, timeout=PROGRESS_INTERVAL, return_when=FIRST_COMPLETED)
                drain()
                for future in finished:
                    index = futures[future]
                    try:
                        results[index] = future.result()
                    except Exception as exc:
                        for other in pending:
                            other.cancel()
                        label = tasks[index].label or tasks[index].function.__name__
                        raise TaskError(f"task {label} failed in a worker process: {exc}") from exc
                    bar.advance(tasks[index].frames - reported[index])
                    reported[index] = tasks[index].frames
        progress_queue.close()
        return results


class DaskExecutor:
    """Send tasks to an existing Dask cluster; ``address`` is the scheduler's ``host:port``.

    The workers must be able to import ``experiments``, ``rtfa`` and ``simulators`` (install
    this project on them).
    """

    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError as exc:
            raise RuntimeError("--executor dask://host:port needs the dask extra: "
                               "pip install 'rtfa[dask]' (dask[distributed])") from exc
        if not address or ":" not in address:
            raise ValueError(f"the Dask scheduler address must be host:port, got {address!r}")
        self.address = address if "://" in address else f"tcp://{address}"
        self._client_class = Client

    def describe(self) -> str:
        return f"Dask cluster at {self.address}"

    def run(self, tasks: list[Task], bar: ProgressBar) -> list[Completed]:
        from distributed import as_completed

        with self._client_class(self.address) as client:
            futures = [client.submit(_timed_call, t.function, t.kwargs, _ignore_progress, pure=False,
                                     key=f"rtfa-{t.label or t.function.__name__}-{i}-{os.getpid()}-{time.time_ns()}")
                       for i, t in enumerate(tasks)]
            index = {future.key: i for i, future in enumerate(futures)}
            for future in as_completed(futures):
                i = index[future.key]
                if future.status == "error":
                    label = tasks[i].label or tasks[i].function.__name__
                    client.cancel(futures)
                    raise TaskError(f"task {label} failed on the Dask cluster: {future.exception()}") \
                        from future.exception()
                bar.advance(tasks[i].frames)
            return client.gather(futures)


def make_executor(spec: str | None = None, jobs: int | None = None):
    """The executor for the CLI's ``--executor`` (None/'local', or 'dask://host:port') and ``--jobs``."""
    if spec is None or spec == "local":
        return LocalExecutor(jobs)
    if spec.startswith("dask://"):
        return DaskExecutor(spec[len("dask://"):])
    raise ValueError(f"--executor must be 'local' or 'dask://host:port', got {spec!r}")
