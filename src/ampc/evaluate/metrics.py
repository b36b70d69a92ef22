"""The evaluation's metrics as plain functions of trajectories and controls."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ampc.success import diverged, episode_success, target_half_widths  # noqa: F401  (part of this module's API)


def control_rmse(u_true: np.ndarray, u_pred: np.ndarray) -> float:
    """The report's RMSE: ``sqrt( sum_i sum_j (u_true_ij - u_pred_ij)^2 / (nu * n) )``.

    :param u_true: ``(n, nu)`` reference controls (the MPC's labels).
    :param u_pred: ``(n, nu)`` controls to compare.
    :returns: the RMSE, or NaN for ``n = 0``.
    """
    a = np.asarray(u_true, dtype=float)
    b = np.asarray(u_pred, dtype=float)
    if a.size == 0:
        return float("nan")
    return float(np.sqrt(np.sum((a - b) ** 2) / a.size))


def rmse_per_control(u_true: np.ndarray, u_pred: np.ndarray) -> np.ndarray:
    """The RMSE of each control on its own, in that control's unit: ``(nu,)`` (NaN for ``n = 0``).

    :param u_true: ``(n, nu)`` reference controls (the MPC's labels).
    :param u_pred: ``(n, nu)`` controls to compare.
    """
    a = np.asarray(u_true, dtype=float)
    b = np.asarray(u_pred, dtype=float)
    if not len(a):
        return np.full(a.shape[-1] if a.ndim == 2 else 0, np.nan)
    return np.sqrt(np.mean((a - b) ** 2, axis=0))


def bootstrap_rmse_interval(u_true: np.ndarray, u_pred: np.ndarray, resamples: int,
                            rng: np.random.Generator, level: float = 0.95) -> list[float] | None:
    """The bootstrap percentile interval of :func:`control_rmse` over a sample of states.

    The states are resampled with replacement ``resamples`` times; the interval holds the middle
    ``level`` of the resampled RMSEs.  It measures the error of estimating the RMSE of all the
    visited states from a uniform sample of them.

    :returns: ``[low, high]``, or ``None`` for fewer than two states.
    """
    a = np.asarray(u_true, dtype=float)
    b = np.asarray(u_pred, dtype=float)
    if len(a) < 2:
        return None
    sq = np.sum((a - b) ** 2, axis=1)
    n, nu = len(sq), a.shape[1]
    means = np.empty(int(resamples))
    for k in range(len(means)):
        means[k] = sq[rng.integers(0, n, size=n)].mean()
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(np.sqrt(means / nu), [tail, 100 - tail])
    return [float(low), float(high)]


def closed_loop_cost(states: np.ndarray, controls: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``sum_t x_t' Q x_t + u_t' R u_t`` over the T applied steps of each episode.

    :param states: ``(n, T + 1, nx)``; the final state carries no cost.
    :param controls: ``(n, T, nu)``.
    :returns: ``(n,)`` costs; ``inf`` where the episode is not finite.
    """
    x = np.asarray(states, dtype=float)[:, :-1]
    u = np.asarray(controls, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        c = np.einsum("nti,ij,ntj->n", x, q, x) + np.einsum("nti,ij,ntj->n", u, r, u)
    return np.where(np.isfinite(c), c, np.inf)


def summary(values: np.ndarray, quantiles: Sequence[tuple[str, float]] = (("median", 50), ("p95", 95))) -> dict:
    """Named percentiles of ``values``; a percentile that touches an infinite value is ``inf``.

    NaNs are ignored; an empty input gives NaN.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[~np.isnan(v)]
    if v.size == 0:
        return {name: float("nan") for name, _ in quantiles}
    big = np.finfo(float).max / 4
    capped = np.where(np.isinf(v), np.sign(v) * big, v)
    out = {}
    for name, q in quantiles:
        p = float(np.percentile(capped, q))
        out[name] = float(np.sign(p) * np.inf) if abs(p) > big / 1e6 else p
    return out


def json_ready(obj: object) -> object:
    """``obj`` with NumPy scalars made Python numbers and non-finite floats made ``None``."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    return obj


def steps_outside_box(plant, states: np.ndarray) -> np.ndarray:
    """Per episode, the steps at which the state lies outside the box B after the episode first
    entered it (a start outside B is not counted until it has been in B; a non-finite state counts
    as outside).

    :param states: ``(n, T + 1, nx)``.
    :returns: ``(n,)`` integer counts.
    """
    x = np.asarray(states, dtype=float)
    with np.errstate(invalid="ignore"):
        inside = plant.in_box(x) & np.all(np.isfinite(x), axis=-1)
    entered = np.maximum.accumulate(inside, axis=1)
    return np.sum(entered & ~inside, axis=1).astype(np.int64)
