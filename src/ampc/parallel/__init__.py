"""Executors: run labelling work on every core (local process pool) or a Ray cluster.

Work is a list of tasks, each a picklable argument to a module-level function.  Results come
back *as they finish* together with the task's index, so a caller can write each one to disk at
once: a killed run loses only the tasks in flight.  Workers build their teacher once and reuse
it (see :func:`ampc.teacher.cached_teacher`).
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator, Protocol


class Executor(Protocol):
    """Runs ``fn(task)`` for every task; yields ``(index, result)`` in completion order."""

    workers: int

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[tuple[int, Any]]: ...

    def close(self) -> None: ...


def run_bounded(
    tasks: Iterable[Any], *, submit: Callable[[Any], Any], wait_any: Callable[[list], Iterable[Any]],
    result: Callable[[Any, int], Any], max_in_flight: int, pending: dict,
) -> Iterator[tuple[int, Any]]:
    """Keep at most ``max_in_flight`` tasks submitted; yield ``(index, result)`` as each finishes.

    Shared by the executors: ``submit(task)`` returns a handle, ``wait_any(handles)`` the handles
    that are done (at least one), ``result(handle, index)`` the task's result.  ``pending``
    (handle -> index) is the caller's, so that it can cancel what is left if it stops early.
    """
    it = enumerate(tasks)
    for i, task in itertools.islice(it, max_in_flight):
        pending[submit(task)] = i
    while pending:
        for handle in wait_any(list(pending)):
            i = pending.pop(handle)
            yield i, result(handle, i)
            following = next(it, None)
            if following is not None:
                pending[submit(following[1])] = following[0]


class _Closing:
    """``with make_executor(...) as ex:`` closes the executor at the end."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _single_thread() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


class SerialExecutor(_Closing):
    """Everything in this process, in order (``--workers 1``)."""

    workers = 1

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        for i, task in enumerate(tasks):
            yield i, fn(task)

    def close(self) -> None:
        pass


class LocalExecutor(_Closing):
    """A pool of ``workers`` processes on this machine (the default backend).

    :param workers: number of processes; each solves one task at a time on one core.
    :param max_in_flight: tasks submitted ahead of the results (default ``2 * workers``).
    """

    def __init__(self, workers: int, *, max_in_flight: int | None = None) -> None:
        self.workers = workers
        self.max_in_flight = max_in_flight or 2 * workers
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_single_thread)

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        yield from run_bounded(
            tasks, submit=lambda task: self._pool.submit(fn, task),
            wait_any=lambda handles: wait(handles, return_when=FIRST_COMPLETED)[0],
            result=lambda fut, i: fut.result(), max_in_flight=self.max_in_flight, pending={},
        )

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_executor(workers: int | None = None, backend: str = "local", address: str | None = None) -> Executor:
    """The executor for ``--workers``, ``--backend`` and ``--address``.

    ``workers=None`` uses every core.  ``backend='ray'`` connects to a Ray cluster at ``address``
    (or starts a local one) -- see :mod:`ampc.parallel.ray_backend`.
    """
    from ampc.errors import AmpcError

    if workers is not None and workers < 1:
        raise AmpcError(f"--workers must be at least 1, got {workers}")
    if backend == "local":
        workers = workers or os.cpu_count() or 1
        return SerialExecutor() if workers == 1 else LocalExecutor(workers)
    if backend == "ray":
        from ampc.parallel.ray_backend import RayExecutor

        return RayExecutor(workers, address=address)  # None: every CPU of the cluster
    raise AmpcError(f"unknown backend {backend!r}: use local or ray")
