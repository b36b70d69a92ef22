"""Initial states inside and outside the training box, and parameters in their ranges."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, Sequence

import numpy as np
from numpy.typing import NDArray

from ampc.plants import Plant

if TYPE_CHECKING:
    from ampc.ocp import Parameter

Region = Literal["inside", "outside"]
REGIONS: tuple[str, ...] = ("inside", "outside")


def sample_initial_states(
    plant: Plant, n: int, region: str, rng: np.random.Generator, *, outer_scale: float = 1.5
) -> np.ndarray:
    """``n`` initial states drawn from ``region``.

    * ``inside``: uniform in the training box B.
    * ``outside``: uniform in ``outer_scale`` x B with at least one coordinate outside B
      (rejection sampling).  The previous controls of a plant augmented with them (an input-rate
      term's ``<control>_prev`` states, :meth:`ampc.plants.Plant.with_previous_control`) stay
      uniform in their rows of B, the control bounds: a deployed controller feeds back controls
      it applied, which are within the bounds, so only the physical states leave B.

    :param plant: gives the box B.
    :param n: number of states.
    :param region: ``inside`` or ``outside``.
    :param rng: the random generator (the caller owns the seed).
    :param outer_scale: size of the outer box relative to B, for ``outside``.
    """
    from ampc.errors import AmpcError

    if region not in REGIONS:
        raise AmpcError(f"unknown region {region!r}: use inside or outside")
    if n < 0:
        raise AmpcError(f"number of states must be non-negative, got {n}")
    from ampc.errors import check_work

    check_work(n, 1, where="initial states")
    centre: NDArray[np.float64] = plant.state_box.mean(axis=1)
    half: NDArray[np.float64] = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    if region == "inside":
        return centre + rng.uniform(-1.0, 1.0, size=(n, plant.nx)) * half
    prev = slice(plant.base_nx, plant.nx)  # the previous controls, if any: kept to their bounds
    out = np.empty((0, plant.nx))
    while len(out) < n:
        offset = rng.uniform(-outer_scale, outer_scale, size=(max(2 * (n - len(out)), 16), plant.nx))
        offset[:, prev] /= outer_scale  # the same draws, mapped into [-1, 1]: the physical states' unchanged
        draw = centre + offset * half
        draw = draw[~plant.in_box(draw)]
        out = np.concatenate([out, draw])
    return out[:n]


def sample_parameters(parameters: Sequence[Parameter], n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of the declared ``parameters`` (``(n, np)``), each uniform in its range
    ``[low, high]``, drawn from ``rng`` (the caller owns the seed).

    With no parameters the result is ``(n, 0)`` and ``rng`` is left untouched, so that a run
    without parameters draws exactly what it drew before they existed.
    """
    from ampc.errors import AmpcError

    if n < 0:
        raise AmpcError(f"number of parameter rows must be non-negative, got {n}")
    if not parameters:
        return np.empty((n, 0))
    low: NDArray[np.float64] = np.array([p.low for p in parameters], dtype=float)
    high: NDArray[np.float64] = np.array([p.high for p in parameters], dtype=float)
    draw: NDArray[np.float64] = rng.uniform(0.0, 1.0, size=(n, len(parameters)))
    return low + draw * (high - low)


def parameter_rng(seed: int) -> np.random.Generator:
    """The generator of a collection's per-episode parameters: a stream of its own beside the
    initial states' (``default_rng(seed)``), so that episode ``i``'s state and parameters do
    not depend on how many episodes are drawn."""
    return np.random.default_rng([int(seed), PARAMETER_STREAM])


#: The second word of :func:`parameter_rng`'s seed (the parameters' stream).
PARAMETER_STREAM = 11


# ------------------------------------------------ setpoint schedules (the evaluation's and DAgger's)
def _bounds(parameters: Sequence[Parameter], margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    low = np.array([p.low for p in parameters], dtype=float)
    high = np.array([p.high for p in parameters], dtype=float)
    width = high - low
    return low - margin * width, high + margin * width


def draw_parameters(parameters: Sequence[Parameter], n: int, rng: np.random.Generator, *, outside: bool = False,
                    margin: float = 0.1) -> np.ndarray:
    """``(n, np)`` rows uniform in the ranges, or (``outside``) uniform in the ranges widened by
    ``margin`` x the range at each end with at least one parameter outside its range."""
    k = len(parameters)
    if not outside:
        low, high = _bounds(parameters)
        drawn: NDArray[np.float64] = low + rng.uniform(0.0, 1.0, size=(n, k)) * (high - low)
        return drawn
    if margin <= 0:
        from ampc.errors import AmpcError

        raise AmpcError("outside-range parameters need parameter_margin > 0")
    low, high = _bounds(parameters, margin)
    inner_low, inner_high = _bounds(parameters)
    out = np.empty((0, k))
    while len(out) < n:
        draw = low + rng.uniform(0.0, 1.0, size=(max(2 * (n - len(out)), 16), k)) * (high - low)
        inside = np.all((draw >= inner_low) & (draw <= inner_high), axis=1)
        out = np.concatenate([out, draw[~inside]])
    return out[:n]


def target_parameters(ocp: Any) -> tuple[int, ...]:
    """Indices of the OCP's parameters that its ``target(p)`` depends on (the setpoints)."""
    import casadi as ca

    fn = getattr(ocp, "functions", {}).get("target")
    if fn is None or not ocp.n_params:
        return ()
    p = ca.SX.sym("p", ocp.n_params)
    r = fn(p)
    return tuple(i for i in range(ocp.n_params) if ca.depends_on(r, p[i]))


def setpoint_schedule(parameters: Sequence[Parameter], base: np.ndarray, steps: int, every: int, indices: Sequence[int],
                      rng: np.random.Generator, *, outside: bool = False, margin: float = 0.1) -> np.ndarray:
    """``(n, T, np)``: ``base`` ``(n, np)`` on every step, with the columns ``indices`` redrawn
    (as :func:`draw_parameters`, per column) at every step ``t`` that is a positive multiple of
    ``every``; the first segment keeps ``base``."""
    base = np.asarray(base, dtype=float)
    n = len(base)
    out = np.repeat(base[:, None, :], steps, axis=1)
    indices = list(indices)
    if every <= 0 or not indices:
        return out
    sub = [parameters[i] for i in indices]
    for start in range(every, steps, every):
        # each change draws every episode's new setpoint; outside: beyond the range, as the first
        new = draw_parameters(sub, n, rng, outside=outside, margin=margin)
        out[:, start:, indices] = new[:, None, :]
    return out
