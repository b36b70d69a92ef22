"""Helpers shared by the benchmarks: single-thread setup, statistics, machine info, output."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

#: Thread-count variables pinned to 1 so that every timing is of one core.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

#: Where the benchmarks write their JSON (git-ignored).
RESULTS_DIR = Path(__file__).resolve().parent / "results"


def single_thread() -> None:
    """Pin BLAS/OpenMP to one thread.  Call before NumPy/CasADi are imported."""
    for var in THREAD_VARS:
        os.environ[var] = "1"


def summarise(values: Iterable[float]) -> dict[str, float | int]:
    """Median, 95th percentile, max, mean and count of ``values`` (NaN-free input expected)."""
    import numpy as np

    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return {"n": 0, "median": float("nan"), "p95": float("nan"), "max": float("nan"), "mean": float("nan")}
    return {
        "n": int(v.size),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git_commit(root: Path) -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        )
        return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except Exception:
        return None


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (other work on the machine skews timings)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def machine_info() -> dict[str, Any]:
    """Platform, CPU, Python and library versions, thread settings and the git commit."""
    cpu_model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu_model = platform.processor() or None
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": cpu_model,
        "cpu_count": os.cpu_count(),
        "cpu_affinity": affinity,
        "python": sys.version.split()[0],
        "versions": {d: _version(d) for d in ("ampc", "casadi", "numpy", "scipy", "do-mpc")},
        "threads": {var: os.environ.get(var) for var in THREAD_VARS},
        "load_average": load_average(),
        "git_commit": _git_commit(Path(__file__).resolve().parent.parent),
    }


def command_line() -> str:
    """The command line this process was started with (interpreter, ``-m`` and arguments)."""
    import shlex

    return shlex.join(getattr(sys, "orig_argv", [sys.executable, *sys.argv]))


def write_json(name: str, payload: dict[str, Any], results_dir: Path = RESULTS_DIR) -> Path:
    """Write ``payload`` to ``<results_dir>/<name>.json`` (pretty-printed) and return the path."""
    results_dir.mkdir(parents=True, exist_ok=True)
    path = results_dir / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2, default=_jsonable) + "\n")
    return path


def _jsonable(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


# ---------------------------------------------------------------------------- shared by the newer benchmarks
class Run:
    """One benchmark process: the load at its start, its wall time, and where its JSON goes.

    :param name: the result's file stem (``results/<name>.json``).
    :param results_dir: where the JSON is written.
    """

    def __init__(self, name: str, results_dir: Path = RESULTS_DIR) -> None:
        import time

        self.name, self.results_dir = name, results_dir
        self.load_at_start = load_average()
        self._started = time.perf_counter()

    def finish(self, results: dict[str, Any], show: Any = None) -> Path:
        """Add the run's wall time, machine info and command line to ``results``; write the JSON.

        :param results: the benchmark's results (completed in place).
        :param show: ``show(results)`` prints the tables, after the JSON is written.
        """
        import time

        results["total_runtime_s"] = time.perf_counter() - self._started
        results["machine"] = machine_info()
        results["machine"]["load_average_at_start"] = self.load_at_start
        results["command"] = command_line()
        path = write_json(self.name, results, self.results_dir)
        if show is not None:
            show(results)
        print(f"wrote {path}")
        return path


def parser(doc: str, quick_help: str) -> Any:
    """An ``argparse`` parser described by ``doc``'s first paragraph, with ``--quick`` and ``--results-dir``.

    :param doc: the benchmark module's docstring (``--help`` shows all of it).
    :param quick_help: what ``--quick`` shrinks, for its help line.
    """
    import argparse

    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help=quick_help)
    p.add_argument("--results-dir", type=Path, default=RESULTS_DIR,
                   help="folder of the JSON (default benchmarks/results)")
    return p


def console() -> Any:
    """A Rich console at least 150 columns wide (tables stay readable in logs)."""
    from rich.console import Console

    return Console(width=max(Console().width, 150))


def table(title: str, columns: Iterable[str], rows: Iterable[Iterable[Any]]) -> Any:
    """A Rich table: the first column left-aligned, the others right-aligned, cells as ``str``."""
    from rich.table import Table

    out = Table(title=title, title_justify="left")
    for i, col in enumerate(columns):
        out.add_column(col, justify="left" if i == 0 else "right", no_wrap=i == 0)
    for row in rows:
        out.add_row(*("-" if v is None else str(v) for v in row))
    return out


def ms(seconds: float | None, digits: int = 2) -> str:
    """Seconds as milliseconds with ``digits`` decimals (``-`` when missing or not finite)."""
    import math

    return "-" if seconds is None or not math.isfinite(seconds) else f"{1e3 * seconds:.{digits}f}"


class scratch_cwd:
    """``with scratch_cwd() as path:`` runs in a fresh temporary folder, removed afterwards.

    Nothing that a solver or a peer library writes to the working directory lands in the tree.
    """

    def __enter__(self) -> Path:
        import tempfile

        self._cwd = os.getcwd()
        self._tmp = tempfile.TemporaryDirectory(prefix="ampc-bench-")
        os.chdir(self._tmp.name)
        return Path(self._tmp.name)

    def __exit__(self, *exc: object) -> None:
        os.chdir(self._cwd)
        self._tmp.cleanup()


def unholdable_starts(mpc_validation: Path | None, samples: int) -> Any:
    """``(samples,)`` bool: the starts that ``ampc validate --policy mpc``'s folder found
    unholdable (its ``failing_states.parquet``); all ``False`` without a folder."""
    import numpy as np
    import pyarrow.parquet as pq

    unholdable = np.zeros(samples, dtype=bool)
    if mpc_validation is not None:
        failing = pq.read_table(Path(mpc_validation) / "failing_states.parquet").to_pandas()
        gone = failing.episode[~failing.holdable].to_numpy()
        unholdable[gone[gone < samples]] = True
    return unholdable
