"""Compile the MPC's CasADi functions to C once and cache the shared library on disk.

CasADi's own ``jit`` option compiles in every process (~10 s per teacher, in every worker).
Here the NLP functions of a solver (``nlp``, ``nlp_f``, ``nlp_g``, ``nlp_grad_f``, ``nlp_jac_g``,
``nlp_hess_l``: what ``Function.generate_dependencies`` writes) and other functions (the initial
guesses) are generated as C, compiled into a shared library named by a hash, and loaded with
``nlpsol(name, solver, library, opts)`` / ``external(name, library)``.  Later builds, in this
process or any other (forked workers, later runs), load the library in milliseconds.

* Cache directory: ``$AMPC_CACHE_DIR/teacher`` when that variable is set, else
  ``~/.cache/ampc/teacher``.
* Key: SHA-256 of a description of the functions -- the generated C source
  (:func:`compile_functions`), or what the source is generated from (:func:`compile_cached`:
  CasADi's serialization of the NLP and the solver options, cheaper to compute than the source,
  which is then generated only when the library is not in the cache) -- with the CasADi version,
  the compiler command and flags, and the platform.
* Writes are atomic (compiled to a temporary name in the cache directory, then renamed) and
  guarded by a lock file, so concurrent processes compile a problem once.
* Several libraries compile in parallel (:class:`Compiles`, in a thread of their own, so that an
  MPC teacher labels on CasADi's virtual machine meanwhile), as many at once as the cores allow
  and as fit in the available memory by an estimate from the sources' size
  (:func:`compiler_memory`: a large OCP's functions hold gcc at 100+ times their source's size).
* Compiler: ``$CC`` if set, else ``cc`` or ``gcc`` on the ``PATH``.  Without one (or if
  compilation fails) :func:`compile_functions` returns ``None`` and the caller evaluates the
  functions with CasADi's virtual machine instead: the same operations in the same order, so the
  same numbers, only slower.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
import weakref
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Sequence

import casadi as ca
import numpy as np

from ampc import resources

#: Flags of the C compiler.  ``-O1`` compiles the ~25k lines of straight-line code of an N = 20
#: problem in a few seconds; ``-O2`` takes 2.5x as long for no measurable speed-up.  No fused
#: multiply-add contraction, so the compiled functions compute exactly what CasADi's virtual
#: machine computes (the same operations in the same order): labels do not depend on ``jit``.
CFLAGS: tuple[str, ...] = ("-O1", "-ffp-contract=off", "-fPIC", "-shared")


def cache_dir() -> Path:
    """``$AMPC_CACHE_DIR/teacher`` if set, else ``~/.cache/ampc/teacher``."""
    root = os.environ.get("AMPC_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "ampc") / "teacher"


def find_compiler() -> str | None:
    """The C compiler to use (``$CC``, else ``cc`` / ``gcc`` on the PATH), or ``None``."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or (cc if Path(cc).is_file() else None)
    for name in ("cc", "gcc"):
        found = shutil.which(name)
        if found:
            return found
    return None


#: Held while CasADi generates C source: callers compile several libraries from threads.
_GENERATING = threading.Lock()


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive advisory lock on ``path`` (no-op where ``fcntl`` is missing)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def compile_functions(tag: str, sources: Sequence[str]) -> Path | None:
    """Compile C ``sources`` into one cached shared library keyed by the sources; its path, or
    ``None`` on failure.

    :param tag: a readable prefix of the library's file name (e.g. the plant's name).
    :param sources: C translation units (CasADi-generated code; helpers are ``static``).
    """
    return compile_cached(tag, sources, lambda: sources)


def library_path(tag: str, key: Sequence[str]) -> Path | None:
    """Where the cached shared library named by ``key`` lives (it may not exist yet), or ``None``
    without a C compiler.  Arguments as :func:`compile_cached`."""
    cc = find_compiler()
    if cc is None:
        return None
    digest = hashlib.sha256()
    for part in (ca.__version__, cc, " ".join(CFLAGS), sys.platform, platform.machine(), *key):
        digest.update(part.encode())
        digest.update(b"\0")
    return cache_dir() / f"{_safe(tag)}_{digest.hexdigest()[:24]}.so"


def _safe(tag: str) -> str:
    """``tag`` as a file-name prefix."""
    return "".join(c if c.isalnum() else "_" for c in tag)[:40]


def compile_cached(tag: str, key: Sequence[str], sources: Callable[[], Sequence[str]]) -> Path | None:
    """The cached shared library named by ``key``, compiled from ``sources()`` if it is not in the
    cache yet; its path, or ``None`` on failure.

    :param tag: a readable prefix of the library's file name (e.g. the plant's name).
    :param key: strings that determine the sources completely (e.g. the serialized functions and
        the options they are generated with); hashed with the CasADi version, the compiler and
        its flags, and the platform.
    :param sources: returns the C translation units; called only on a cache miss.
    """
    lib, cc = library_path(tag, key), find_compiler()
    if lib is None or cc is None:
        return None
    if lib.is_file():
        return lib
    directory = lib.parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with _locked(directory / f"{lib.stem}.lock"):
            if lib.is_file():  # another process compiled it while we waited
                return lib
            with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as build:
                files = []
                generated = generate(sources)  # CasADi's code generator is not thread-safe; the compilers are
                for i, source in enumerate(generated):
                    path = Path(build) / f"{_safe(tag)}_{i}.c"
                    path.write_text(source)
                    files.append(str(path))
                out = Path(build) / lib.name
                result = subprocess.run([cc, *CFLAGS, *files, "-o", str(out), "-lm"],
                                        capture_output=True, text=True)
                if result.returncode != 0 or not out.is_file():
                    warnings.warn(f"ampc: compiling the MPC functions failed ({cc}); using CasADi's "
                                  f"virtual machine instead.\n{result.stderr[-2000:]}", stacklevel=3)
                    return None
                os.replace(out, lib)  # atomic: readers see no library or a complete one
        return lib
    except OSError as exc:
        warnings.warn(f"ampc: cannot compile or cache the MPC functions in {directory} ({exc}); "
                      "using CasADi's virtual machine instead.", stacklevel=3)
        return None


#: A C compiler's peak memory, estimated from the size of its sources: gcc 12 held 125 to 145
#: bytes per byte of CasADi-generated source (peak resident memory at ``-O0`` and ``-O1`` of the
#: quadrotor's and the 3-ball chain's NLP functions, 8 to 12 MB of C each), plus its own ~100 MB;
#: the estimate errs high (by ~35% there): the peak follows a file's largest function (the
#: Hessian of the Lagrangian, about half of it), not the whole file.
COMPILER_BYTES_PER_SOURCE_BYTE = 160
COMPILER_BASE_BYTES = 200 * 2**20


def compiler_memory(sources: Sequence[str]) -> int:
    """Estimated peak bytes of one compiler on ``sources`` (see :data:`COMPILER_BYTES_PER_SOURCE_BYTE`)."""
    return COMPILER_BASE_BYTES + COMPILER_BYTES_PER_SOURCE_BYTE * sum(len(s) for s in sources)


def available_memory() -> int | None:
    """Bytes that new processes can use now (:func:`ampc.resources.available_memory`), or ``None``."""
    return resources.available_memory()


def memory_shortfall(jobs: Sequence[tuple[str, Sequence[str], Sequence[str]]]) -> str | None:
    """Why the largest of ``jobs`` (``(tag, key, sources)``) cannot be compiled in the memory
    available now (more than 80% of it by :func:`compiler_memory`'s estimate), or ``None``."""
    available = available_memory()
    if available is None or not jobs:
        return None
    sources = max((s for _, _, s in jobs), key=compiler_memory)
    need = compiler_memory(sources)
    if need <= 0.8 * available:
        return None
    return (f"compiling the MPC's largest library would need about {need / 2**30:.1f} GB (estimated from its "
            f"{sum(len(s) for s in sources) / 2**20:.0f} MB of C) and {available / 2**30:.1f} GB are available")


def _cores() -> int:
    return resources.usable_cores()


class Compiles:
    """Several libraries compiled (cached, locked and written atomically as by
    :func:`compile_cached`) in a thread of their own, so that the caller can go on meanwhile.

    At most ``workers`` compilers run at once, and together no more than ``memory`` bytes by
    :func:`compiler_memory`'s estimate (one always runs, however large): the largest sources first,
    then any that fits beside those running.  Each ``sources`` is generated already (CasADi's
    code generator is not thread-safe; the compilers are).

    In a process forked while the compile runs (a worker), the thread does not exist: there
    :meth:`done` is whether every library is in the cache, which the parent's thread fills.

    :param jobs: ``(tag, key, sources)`` per library, as :func:`compile_cached`'s arguments (here
        the sources themselves).
    :param workers: most compilers at once (default: the cores this process may use).
    :param memory: most bytes the compilers may hold together (default: 80% of
        :func:`available_memory`; unbounded where that is unknown).
    """

    def __init__(self, jobs: Sequence[tuple[str, Sequence[str], Sequence[str]]], *,
                 workers: int | None = None, memory: int | None = None) -> None:
        self.jobs = [(tag, list(key), list(sources)) for tag, key, sources in jobs]
        self.paths = [library_path(tag, key) for tag, key, _ in self.jobs]
        self.estimates = [compiler_memory(sources) for _, _, sources in self.jobs]
        self.workers = max(1, workers or _cores())
        if memory is None:
            available = available_memory()
            memory = int(0.8 * available) if available is not None else None
        self.memory = memory
        self.results: list[Path | None] = [None] * len(self.jobs)
        #: the largest number of compilers and estimated bytes that ran at once
        self.peak = (0, 0)
        self._pid = os.getpid()
        # a daemon, waited for at exit by _finish_at_exit (which says so, and lets Ctrl-C skip it)
        self._thread = threading.Thread(target=self._run, name="ampc-compile", daemon=True)
        _wait_at_exit()
        _IN_FLIGHT.add(self)
        self._thread.start()

    def _fits(self, i: int, count: int, held: int) -> bool:
        if count == 0:
            return True
        return count < self.workers and (self.memory is None or held + self.estimates[i] <= self.memory)

    def _run(self) -> None:
        waiting = sorted(range(len(self.jobs)), key=lambda i: -self.estimates[i])
        state = {"count": 0, "held": 0}
        changed = threading.Condition()

        def one(i: int) -> None:
            tag, key, sources = self.jobs[i]
            try:
                self.results[i] = compile_cached(tag, key, lambda: sources)
            finally:
                with changed:
                    state["count"] -= 1
                    state["held"] -= self.estimates[i]
                    changed.notify_all()

        threads = []
        with changed:
            while waiting:
                fitting = [i for i in waiting if self._fits(i, state["count"], state["held"])]
                if not fitting:
                    changed.wait()
                    continue
                i = fitting[0]
                waiting.remove(i)
                state["count"] += 1
                state["held"] += self.estimates[i]
                self.peak = (max(self.peak[0], state["count"]), max(self.peak[1], state["held"]))
                thread = threading.Thread(target=one, args=(i,), name="ampc-compile-one")
                thread.start()
                threads.append(thread)
        for thread in threads:
            thread.join()

    def done(self) -> bool:
        """Whether the compile has ended (successfully or not)."""
        if os.getpid() != self._pid:
            return all(p is not None and p.is_file() for p in self.paths)
        return not self._thread.is_alive()

    def result(self, timeout: float | None = None) -> list[Path | None] | None:
        """Each library's path (``None`` where it failed), once the compile has ended; ``None``
        if it has not within ``timeout`` seconds.  In a forked process: the paths once every
        library is in the cache, polled until ``timeout`` or until the compiling process is gone."""
        if os.getpid() != self._pid:
            deadline = None if timeout is None else time.monotonic() + timeout
            while not self.done():
                if (deadline is not None and time.monotonic() >= deadline) or not _alive(self._pid):
                    return None
                time.sleep(0.1)
            return list(self.paths)
        self._thread.join(timeout)
        return None if self._thread.is_alive() else list(self.results)


#: The compiles started by this process, for :func:`_finish_at_exit`.
_IN_FLIGHT: "weakref.WeakSet[Compiles]" = weakref.WeakSet()
#: What a process that ends while its teacher's C compiles says before it waits for the compile.
EXIT_NOTICE = ("ampc: the MPC's C functions are still compiling; waiting for them so that later runs find them "
               "cached (Ctrl-C skips this: what was computed is written, only the cache is not)")


def _wait_at_exit() -> None:
    """Register :func:`_finish_at_exit` (once) after weakref's own exit hook, so that it runs first
    (atexit runs in reverse order): that hook removes the compilers' temporary build folders."""
    global _EXIT_REGISTERED
    if not _EXIT_REGISTERED:
        weakref.finalize(_wait_at_exit, lambda: None)  # registers weakref.finalize's exit hook, if not yet
        atexit.register(_finish_at_exit)
        _EXIT_REGISTERED = True


_EXIT_REGISTERED = False


def _finish_at_exit() -> None:
    """At exit, wait for this process's compiles still in flight (later runs then load them from
    the cache), saying so first; Ctrl-C ends the wait."""
    running = [c for c in list(_IN_FLIGHT) if c._pid == os.getpid() and not c.done()]
    if not running:
        return
    print(EXIT_NOTICE, file=sys.stderr, flush=True)
    try:
        for compiles in running:
            compiles._thread.join()
    except KeyboardInterrupt:
        pass


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - another user's process of that id
        return True
    return True


def generate(sources: Callable[[], Sequence[str]]) -> list[str]:
    """``sources()``, the C source generated by CasADi (one thread at a time)."""
    with _GENERATING:
        return list(sources())


def nlp_source(solver: ca.Function) -> str:
    """C source of an ``nlpsol``'s NLP functions: its oracle ``nlp`` and the derived ``nlp_f``,
    ``nlp_g``, ``nlp_grad_f``, ``nlp_jac_g``, ``nlp_hess_l``, ... (what
    ``Function.generate_dependencies`` writes, here without touching the file system)."""
    cg = ca.CodeGenerator("nlp.c", {})
    cg.add(solver.oracle())
    for name in solver.get_function():
        cg.add(solver.get_function(name))
    return cg.dump()


def function_source(functions: Sequence[ca.Function], name: str = "extra") -> str:
    """C source of plain CasADi functions (loaded back with ``casadi.external``)."""
    cg = ca.CodeGenerator(f"{name}.c", {})
    for f in functions:
        cg.add(f)
    return cg.dump()


class Buffered:
    """A CasADi function evaluated through a ``FunctionBuffer`` into preallocated NumPy arrays
    (dense inputs and outputs): ``args`` are read, ``res`` written by ``__call__``."""

    def __init__(self, f: ca.Function, args: Sequence[np.ndarray | None] = ()) -> None:
        self.f = f
        self.buf, self._eval = f.buffer()
        given = list(args) + [None] * (f.n_in() - len(args))
        self.args = [np.zeros(f.nnz_in(i)) if a is None else np.ascontiguousarray(a, dtype=float)
                     for i, a in enumerate(given)]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self.buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.res):
            self.buf.set_res(i, memoryview(a))

    def __call__(self) -> list[np.ndarray]:
        self._eval()
        return self.res
