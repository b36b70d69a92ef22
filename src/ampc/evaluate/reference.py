"""MPC reference trajectories and MPC labels, computed in parallel and cached on disk.

The MPC closed loop from a set of initial states is the most expensive part of an evaluation
and the same for every learner, so :func:`mpc_reference` stores it in a cache directory keyed by
a SHA-256 content hash of everything it depends on: the plant's description and dynamics
function, ``repr`` of the MPC settings, the initial states' bytes, the number of steps, the
simulator (if it differs from the plant) and the ampc and CasADi versions.  Files are ``.npz``
written without pickle (``np.savez``; read back with ``allow_pickle=False``) to a temporary
file that is then renamed into place, so a killed run never leaves a half-written entry.

The cache directory is ``$AMPC_CACHE_DIR/reference`` when that variable is set, else
``~/.cache/ampc/reference``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import casadi
import numpy as np

import ampc
from ampc.parallel import Executor, cached_teacher
from ampc.plants import Plant
from ampc.sim import Rollout, rollout
from ampc.teacher import Labels, MPCConfig

_TEXT_FIELDS = ("status", "solver")


def default_cache_dir() -> Path:
    """``$AMPC_CACHE_DIR/reference`` if set, else ``~/.cache/ampc/reference``."""
    root = os.environ.get("AMPC_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "ampc") / "reference"


def _plant_identity(plant: Plant) -> dict:
    dyn = plant.dynamics
    return {"describe": plant.describe(),
            "dynamics": f"{getattr(dyn, '__module__', '')}.{getattr(dyn, '__qualname__', repr(dyn))}"}


def reference_key(
    plant: Plant, mpc_config: MPCConfig, states: np.ndarray, steps: int, simulator: Plant | None = None
) -> str:
    """The SHA-256 hex digest that names a reference rollout in the cache.

    :param plant: the MPC's prediction model.
    :param mpc_config: the MPC settings (hashed by ``repr``).
    :param states: ``(n, nx)`` initial states (hashed by their float64 bytes and shape).
    :param steps: control steps per episode.
    :param simulator: the simulated plant when it differs from ``plant``.
    """
    x = np.ascontiguousarray(states, dtype=np.float64)
    head = {
        "plant": _plant_identity(plant),
        "simulator": None if simulator is None else _plant_identity(simulator),
        "mpc": repr(mpc_config),
        "shape": list(x.shape),
        "steps": int(steps),
        "ampc": ampc.__version__,
        "casadi": casadi.__version__,
    }
    h = hashlib.sha256(json.dumps(head, sort_keys=True, default=repr).encode())
    h.update(x.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------- worker functions
def _rollout_task(task: tuple) -> Rollout:
    """Worker: the MPC closed loop from a chunk of initial states."""
    plant, mpc_config, x0, steps, simulator = task
    teacher = cached_teacher(plant, mpc_config)
    return rollout(teacher.label, plant, x0, steps, simulator=simulator)


def _label_task(task: tuple) -> Labels:
    """Worker: MPC labels of a chunk of states."""
    plant, mpc_config, states = task
    return cached_teacher(plant, mpc_config).label(states)


def _chunks(n: int, size: int) -> list[slice]:
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def label_states(
    plant: Plant, mpc_config: MPCConfig, states: np.ndarray, executor: Executor, *, chunk: int = 500
) -> Labels:
    """MPC labels of ``states`` (n, nx), solved in chunks of ``chunk`` states on ``executor``.

    :returns: labels in the order of ``states``.
    """
    states = np.asarray(states, dtype=float).reshape(-1, plant.nx)
    parts = _chunks(len(states), chunk)
    if not parts:
        return _label_task((plant, mpc_config, states))  # empty labels of the right shapes
    tasks = [(plant, mpc_config, states[s]) for s in parts]
    done: dict[int, Labels] = dict(executor.run(_label_task, tasks))
    return Labels.concatenate([done[i] for i in range(len(tasks))])


def _compute_reference(plant, mpc_config, states, steps, executor, simulator) -> Rollout:
    n = len(states)
    # Enough tasks to keep every worker busy and balance uneven episodes, one episode at least.
    size = max(1, -(-n // (4 * max(1, getattr(executor, "workers", 1)))))
    parts = _chunks(n, size)
    tasks = [(plant, mpc_config, states[s], steps, simulator) for s in parts]
    done: dict[int, Rollout] = dict(executor.run(_rollout_task, tasks))
    pieces = [done[i] for i in range(len(tasks))]
    # Each piece's labels are episode-major, so concatenating pieces keeps row i * T + t.
    return Rollout(
        states=np.concatenate([p.states for p in pieces]),
        controls=np.concatenate([p.controls for p in pieces]),
        labels=Labels.concatenate([p.labels for p in pieces]),
    )


# ---------------------------------------------------------------------- cache files
def save_rollout(path: Path, ro: Rollout) -> None:
    """Write ``ro`` (with its labels) to ``path`` as an ``.npz`` without pickle, atomically."""
    arrays = {"states": ro.states, "controls": ro.controls}
    if ro.labels is not None:
        for name in Labels.__dataclass_fields__:
            value = getattr(ro.labels, name)
            arrays[f"labels_{name}"] = value.astype(str) if name in _TEXT_FIELDS else value
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_rollout(path: Path) -> Rollout:
    """Read a rollout written by :func:`save_rollout` (no pickle)."""
    with np.load(path, allow_pickle=False) as data:
        labels = None
        if "labels_controls" in data:
            fields = {}
            for name in Labels.__dataclass_fields__:
                value = data[f"labels_{name}"]
                fields[name] = value.astype(object) if name in _TEXT_FIELDS else value
            labels = Labels(**fields)
        return Rollout(states=data["states"], controls=data["controls"], labels=labels)


def mpc_reference(
    plant: Plant,
    mpc_config: MPCConfig,
    states: np.ndarray,
    steps: int,
    executor: Executor,
    *,
    cache: bool = True,
    cache_dir: str | Path | None = None,
    simulator: Plant | None = None,
) -> Rollout:
    """The MPC in closed loop from each initial state, episodes solved in parallel.

    :param plant: the MPC's prediction model (and the simulated plant unless ``simulator``).
    :param mpc_config: MPC settings.
    :param states: ``(n, nx)`` initial states.
    :param steps: control steps per episode.
    :param executor: runs the episode chunks (see :func:`ampc.parallel.make_executor`).
    :param cache: read and write the on-disk cache (see the module docstring).
    :param cache_dir: cache directory (default :func:`default_cache_dir`).
    :param simulator: the simulated plant, for a model mismatch.
    :returns: a :class:`~ampc.sim.Rollout` with the solver record of every step.
    """
    states = np.atleast_2d(np.asarray(states, dtype=float))
    if simulator is plant:
        simulator = None
    path = None
    if cache:
        key = reference_key(plant, mpc_config, states, steps, simulator)
        path = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        path = path / f"{plant.name}-{key[:40]}.npz"
        if path.exists():
            try:
                ro = load_rollout(path)
                if ro.states.shape == (len(states), steps + 1, plant.nx):
                    return ro
            except Exception:  # a damaged entry is recomputed and overwritten
                pass
    ro = _compute_reference(plant, mpc_config, states, steps, executor, simulator)
    if path is not None:
        save_rollout(path, ro)
    return ro
