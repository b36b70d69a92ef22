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
