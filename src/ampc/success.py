"""The success criterion of an episode (SPEC section 5), below every stage that judges one.

The learners (the falsifier searches for failures of it), the evaluator and validation all use
these functions, so they live here rather than in :mod:`ampc.evaluate`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ampc.plants import Plant


def target_half_widths(plant: Plant, target_set: Sequence[float] | None = None) -> np.ndarray:
    """Half-widths of the target set around the plant's target centre (the origin by default).

    :param plant: its ``target_set`` attribute is used when present, else 5% of the box
        half-width per state.
    :param target_set: overrides the plant's.
    """
    ts = target_set if target_set is not None else getattr(plant, "target_set", None)
    if ts is None:
        ts = 0.05 * (plant.state_high - plant.state_low) / 2
    ts = np.asarray(ts, dtype=float)
    if ts.shape != (plant.nx,):
        from ampc.errors import AmpcError

        raise AmpcError(f"target_set needs {plant.nx} entries, got {ts.shape}")
    return ts


def episode_success(
    plant: Plant, states: np.ndarray, target_set: Sequence[float] | None = None, *, exit_scale: float = 1.05,
    centre: np.ndarray | None = None,
) -> np.ndarray:
    """Which episodes succeed (SPEC section 5).

    An episode succeeds when its trajectory is finite, its final state lies in the target set,
    its state enters the training box B at some step, and from the first such step on it never
    leaves ``exit_scale`` x B.

    :param plant: gives the box.
    :param states: ``(n, T + 1, nx)`` trajectories.
    :param target_set: target half-widths (see :func:`target_half_widths`).
    :param exit_scale: the box, relative to B, that an episode must stay in once in B.
    :param centre: the target set's centre, ``(nx,)`` or one row per episode ``(n, nx)`` (a
        setpoint: :meth:`ampc.ocp.OCP.target_centre` at the episode's final parameters); default
        the plant's ``target_centre``, else the origin.
    :returns: ``(n,)`` booleans.
    """
    x = np.asarray(states, dtype=float)
    finite = np.all(np.isfinite(x), axis=(1, 2))
    with np.errstate(invalid="ignore"):
        if centre is None:
            centre = np.zeros(plant.nx) if plant.target_centre is None else np.asarray(plant.target_centre, dtype=float)
        final_ok = np.all(np.abs(x[:, -1] - centre) <= target_half_widths(plant, target_set), axis=-1)
        inside = plant.in_box(x)
        within = plant.in_box(x, exit_scale)
    entered = inside.any(axis=1)
    first = np.argmax(inside, axis=1)
    after = np.arange(x.shape[1])[None, :] >= first[:, None]
    stays = np.all(within | ~after, axis=1)
    return finite & final_ok & entered & stays


def diverged(plant: Plant, states: np.ndarray, scale: float = 10.0) -> np.ndarray:
    """Mask of states (any leading shape) that are non-finite or outside ``scale`` x B."""
    x = np.asarray(states, dtype=float)
    with np.errstate(invalid="ignore"):
        return ~(np.all(np.isfinite(x), axis=-1) & plant.in_box(x, scale))
