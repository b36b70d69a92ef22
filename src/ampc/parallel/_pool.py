"""The local executors: a process pool whose workers die with the main process, and a serial one.

See :mod:`ampc.parallel` for the faults they handle; :mod:`ampc.parallel.ray_backend` builds on
:class:`Closing` and :func:`single_thread`.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator, Protocol

from ampc.errors import AmpcError
from ampc.parallel import watchdog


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


class Closing:
    """``with make_executor(...) as ex:`` closes the executor at the end."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def single_thread() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


class SerialExecutor(Closing):
    """Everything in this process, in order (``--workers 1``).

    A task whose solve the watchdog stopped (:class:`~ampc.parallel.watchdog.SolveStalled`) runs
    again as ``fn.on_stall(task, states)`` says (those states then fail at once), if ``fn`` has
    that hook; else the one line is raised."""

    workers = 1

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        hook = getattr(fn, "on_stall", None)
        for i, task in enumerate(tasks):
            while True:
                try:
                    value = fn(task)
                    break
                except watchdog.SolveStalled as exc:
                    if hook is None:
                        raise
                    task = hook(task, exc.states)
            yield i, value

    def close(self) -> None:
        pass


PARENT_POLL_S = 0.5
"""How often a pool worker checks that the process that started it is alive."""


def _die_with_parent(parent: int, pdeathsig: bool) -> None:
    """End this worker when ``parent`` ends (at once on Linux; else within :data:`PARENT_POLL_S`)."""
    if pdeathsig and sys.platform.startswith("linux"):
        try:
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the signal was asked for
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="ampc-parent-watch", daemon=True).start()


def _pool_worker_init(parent: int, pdeathsig: bool, notes: str | None = None) -> None:
    """Initializer of a local pool worker: one thread of BLAS, no Ctrl-C, SIGTERM's default action
    (not the command line's handler, forked with it, which raised in every worker and printed its
    traceback when the whole process group was terminated), dies with its parent, leaves the
    watchdog's note in ``notes`` when it ends a stalled solve."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    single_thread()
    _die_with_parent(parent, pdeathsig)
    watchdog.notes_dir = notes


def _run_task(fn: Callable[[Any], Any], index: int, task: Any) -> Any:
    """A pool worker runs work item ``index``: the watchdog's note names it."""
    watchdog.task_index = index
    try:
        return fn(task)
    finally:
        watchdog.task_index = None


class LocalExecutor(Closing):
    """A pool of ``workers`` processes on this machine (the default backend).

    Workers end with this process (also when it is killed), and ignore Ctrl-C: an interrupt
    raises :class:`KeyboardInterrupt` here only, and the pool is stopped at once.  Tasks lost
    with a worker that died (killed, out of memory) run again in a fresh pool, ``retries`` times;
    a task lost more often beside others (a broken pool loses every task in it, also those only
    queued) then runs alone, and when a task's worker has died with it alone more than ``retries``
    times, :meth:`run` raises one :class:`~ampc.errors.AmpcError` line.  A worker the watchdog
    ended (:mod:`ampc.parallel.watchdog`: a solve past its wall-clock limit) leaves a note: its task
    runs again as ``fn.on_stall(task, states)`` says (those states then fail at once), or, without
    that hook, :meth:`run` raises one line naming the state; the tasks lost beside it run again.

    :param workers: number of processes; each solves one task at a time on one core.
    :param max_in_flight: tasks submitted ahead of the results (default ``2 * workers``).
    :param retries: how many times a task lost with a dead worker is run again.
    """

    def __init__(self, workers: int, *, max_in_flight: int | None = None, retries: int = 1) -> None:
        self.workers = workers
        self.max_in_flight = max_in_flight or 2 * workers
        self.retries = retries
        self._ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        self._pool: ProcessPoolExecutor | None = None
        self._pending: dict[Future, tuple[int, Any]] = {}
        self._notes: str | None = None

    def _start_pool(self) -> ProcessPoolExecutor:
        # the parent-death signal follows the thread that forks the workers (the one that submits,
        # for a fork pool): ask for it only from the main thread, whose end is the process's end
        pdeathsig = threading.current_thread() is threading.main_thread()
        if self._notes is None:
            import tempfile

            self._notes = tempfile.mkdtemp(prefix="ampc-watchdog-")
        self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=self._ctx, initializer=_pool_worker_init,
                                         initargs=(os.getpid(), pdeathsig, self._notes))
        return self._pool

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        it = enumerate(tasks)
        again: deque[tuple[int, Any]] = deque()
        lost_count: dict[int, int] = {}  # losses beside other tasks (a broken pool loses every task in it)
        alone_count: dict[int, int] = {}  # losses as the only task in flight: its own worker died
        # tasks lost more than ``retries`` times beside others, or lost alone: run alone, to tell a
        # task that kills its worker from one that was only queued when another did
        solo: deque[tuple[int, Any]] = deque()
        pending = self._pending = {}
        pool = self._pool or self._start_pool()

        def fill() -> None:
            nonlocal pool
            if solo:
                if not pending:
                    item = solo.popleft()
                    try:
                        pending[pool.submit(_run_task, fn, item[0], item[1])] = item
                    except BrokenProcessPool:
                        self._stop(pool)
                        pool = self._start_pool()
                        pending[pool.submit(_run_task, fn, item[0], item[1])] = item
                return
            while len(pending) < self.max_in_flight:
                item = again.popleft() if again else next(it, None)
                if item is None:
                    return
                try:
                    pending[pool.submit(_run_task, fn, item[0], item[1])] = item
                except BrokenProcessPool:  # a worker died after its task was done
                    again.appendleft(item)
                    if pending:
                        return  # those tasks come back lost, and a fresh pool takes over then
                    self._stop(pool)
                    pool = self._start_pool()

        try:
            fill()
            while pending:
                done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                lost: list[tuple[int, Any]] = []
                for fut in sorted(done, key=lambda f: pending[f][0]):
                    item = pending.pop(fut)
                    try:
                        value = fut.result()
                    except BrokenProcessPool:
                        lost.append(item)
                        continue
                    yield item[0], value
                if lost:  # a worker died: the pool is broken, and every task in it is lost
                    for fut, item in sorted(pending.items(), key=lambda kv: kv[1][0]):
                        exc = fut.exception() if fut.done() and not fut.cancelled() else BrokenProcessPool()
                        if exc is None:
                            yield item[0], fut.result()
                        elif isinstance(exc, BrokenProcessPool):
                            lost.append(item)
                        else:
                            raise exc
                    pending.clear()
                    retry = []
                    notes = watchdog.read_notes(self._notes) if self._notes else {}
                    if notes:  # the watchdog ended a stalled solve: the others were lost beside it
                        hook = getattr(fn, "on_stall", None)
                        for item in lost:
                            note = notes.get(item[0])
                            if note is None:
                                retry.append(item)
                            elif hook is None:
                                raise AmpcError(watchdog.stall_line(note, item[0]))
                            else:
                                import numpy as np

                                retry.append((item[0], hook(item[1], np.asarray(note["states"], dtype=float))))
                        lost = []
                    for item in lost:
                        i = item[0]
                        if len(lost) > 1:  # lost beside others: which one killed its worker is unknown
                            lost_count[i] = lost_count.get(i, 0) + 1
                            (retry if lost_count[i] <= self.retries else solo).append(item)
                            continue
                        # lost alone: its own worker died (its work, or the worker was killed)
                        alone_count[i] = alone_count.get(i, 0) + 1
                        if alone_count[i] > self.retries:
                            raise AmpcError(
                                f"a pool worker died {alone_count[i]} times while running work item {i} alone "
                                "(was it killed, or out of memory?); finished chunks are saved: rerun the same "
                                "command to resume, or use --workers 1 to see an error of the work itself"
                            ) from None
                        solo.append(item)
                    self._stop(pool)
                    pool = self._start_pool()
                    again.extendleft(sorted(retry, reverse=True))
                fill()
        except BaseException:  # an interrupt, an error of the work, or the caller stopped early
            if self._pool is pool:
                self._stop(pool, kill=True)
            raise

    def _stop(self, pool: ProcessPoolExecutor, *, kill: bool = False) -> None:
        """Shut ``pool`` down; ``kill``: end its workers first rather than wait for their tasks."""
        if kill:
            for process in list((getattr(pool, "_processes", None) or {}).values()):
                try:
                    process.kill()
                except (OSError, AttributeError, ValueError):
                    pass
        pool.shutdown(wait=True, cancel_futures=True)
        if self._pool is pool:
            self._pool = None

    def close(self) -> None:
        """Stop the pool: at once if tasks are still running (an interrupted run), else cleanly."""
        if self._pool is not None:
            self._stop(self._pool, kill=any(not f.done() for f in self._pending))
        self._pending = {}
        if self._notes is not None:
            import shutil

            shutil.rmtree(self._notes, ignore_errors=True)
            self._notes = None
