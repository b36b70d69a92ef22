"""The report's plots: MPC-vs-network state trajectories and RMSE per DAgger iteration."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence, Union

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402
import numpy as np  # noqa: E402

from ampc.plants import Plant  # noqa: E402
from ampc.sim import Rollout  # noqa: E402

#: Table 1 of the report: ``rmse_policy_states`` per DAgger iteration.
REPORT_TABLE1: dict[int, float] = {0: 0.3208, 2: 0.4332, 4: 0.2552, 6: 0.2539, 8: 0.2441, 10: 0.2324}

Episode = Union[np.ndarray, Rollout]
Series = Union[Sequence[float], np.ndarray, Mapping[str, Sequence[float]]]


def _trajectory(episode: Episode, index: int = 0) -> np.ndarray:
    x = episode.states[index] if isinstance(episode, Rollout) else np.asarray(episode, dtype=float)
    return x[0] if x.ndim == 3 else x


def plot_state_comparison(
    plant: Plant, mpc_rollout_episode: Episode, policy_rollout_episode: Episode, path: str | Path,
    title: str = "", *, index: int = 0, policy_label: str = "network",
) -> Path:
    """One panel per state: the MPC's and the policy's trajectory from the same initial state.

    :param plant: names, units, ``dt`` and the training box (drawn dashed).
    :param mpc_rollout_episode: ``(T + 1, nx)`` MPC trajectory, or a Rollout (episode ``index``).
    :param policy_rollout_episode: the policy's, in the same form.
    :param path: PNG file to write.
    :param title: figure title.
    :param index: episode of a Rollout argument.
    :param policy_label: legend entry of the policy.
    :returns: ``path``.
    """
    xm, xp = _trajectory(mpc_rollout_episode, index), _trajectory(policy_rollout_episode, index)
    cols = 1 if plant.nx == 1 else 2
    rows = math.ceil(plant.nx / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 2.8 * rows), sharex=True, squeeze=False)
    for j, ax in enumerate(axes.flat):
        if j >= plant.nx:
            ax.set_visible(False)
            continue
        ax.plot(np.arange(len(xm)) * plant.dt, xm[:, j], color="C0", lw=1.8, label="MPC")
        ax.plot(np.arange(len(xp)) * plant.dt, xp[:, j], color="C3", lw=1.4, ls="-.", label=policy_label)
        for bound in plant.state_box[j]:
            ax.axhline(bound, color="0.4", ls="--", lw=0.9)
        lo, hi = plant.state_box[j]
        pad = 0.6 * (hi - lo)
        data = np.concatenate([xm[:, j], xp[:, j]])
        data = data[np.isfinite(data)]
        ymin = min(lo, data.min()) if data.size else lo
        ymax = max(hi, data.max()) if data.size else hi
        ax.set_ylim(max(ymin, lo - pad) - 0.05 * pad, min(ymax, hi + pad) + 0.05 * pad)
        ax.set_ylabel(f"{plant.state_names[j]} [{plant.state_units[j]}]")
        ax.grid(alpha=0.3)
        if j >= plant.nx - cols:
            ax.set_xlabel("time [s]")
    axes.flat[0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _band(values: Series) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A series as (centre, low, high): 1-D values, 2-D (runs x iterations) -> mean and +-1 sd,
    or a mapping with ``values`` and ``spread`` (symmetric) or ``low``/``high``."""
    if isinstance(values, Mapping):
        centre = np.asarray(values["values"], dtype=float)
        if "spread" in values:
            s = np.asarray(values["spread"], dtype=float)
            return centre, centre - s, centre + s
        if "low" in values:
            return centre, np.asarray(values["low"], float), np.asarray(values["high"], float)
        return centre, None, None
    v = np.asarray(values, dtype=float)
    if v.ndim == 2:
        m, s = v.mean(axis=0), v.std(axis=0, ddof=1) if len(v) > 1 else np.zeros(v.shape[1])
        return m, m - s, m + s
    return v, None, None


def plot_rmse_by_iteration(
    iterations: Sequence[int], values_by_series: Mapping[str, Series], path: str | Path,
    reference: Mapping[int, float] | None = None, *, reference_label: str = "report (Table 1)",
    title: str = "RMSE per DAgger iteration", ylabel: str = "rmse_policy_states",
) -> Path:
    """RMSE (or any metric) against DAgger iteration, one line per series.

    :param iterations: x values shared by every series.
    :param values_by_series: name -> values; a 2-D array (runs x iterations) is drawn as mean
        with a +-1 sd band, a mapping ``{"values", "spread"}`` or ``{"values", "low", "high"}``
        with that band.
    :param path: PNG file to write.
    :param reference: ``{iteration: value}`` drawn as a reference (e.g. :data:`REPORT_TABLE1`).
    :param reference_label: legend entry of the reference.
    :param title: axes title.
    :param ylabel: y-axis label.
    :returns: ``path``.
    """
    it = np.asarray(iterations)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for k, (name, values) in enumerate(values_by_series.items()):
        centre, low, high = _band(values)
        ax.plot(it, centre, marker="o", ms=4, color=f"C{k}", label=name)
        if low is not None:
            ax.fill_between(it, low, high, color=f"C{k}", alpha=0.2, lw=0)
    if reference:
        ref_it = sorted(reference)
        ax.plot(ref_it, [reference[i] for i in ref_it], "k--", marker="s", ms=4, label=reference_label)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("DAgger iteration")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
