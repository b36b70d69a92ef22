"""Initial states inside and outside the training box (SPEC section 3), and parameters in their ranges."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, Sequence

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
      (rejection sampling).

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
    centre: NDArray[np.float64] = plant.state_box.mean(axis=1)
    half: NDArray[np.float64] = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    if region == "inside":
        return centre + rng.uniform(-1.0, 1.0, size=(n, plant.nx)) * half
    out = np.empty((0, plant.nx))
    while len(out) < n:
        draw = centre + rng.uniform(-outer_scale, outer_scale, size=(max(2 * (n - len(out)), 16), plant.nx)) * half
        draw = draw[~plant.in_box(draw)]
        out = np.concatenate([out, draw])
    return out[:n]


def sample_parameters(parameters: Sequence[Parameter], n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of the declared ``parameters`` (``(n, np)``), each uniform in its range
    ``[low, high]`` (SPEC section 7), drawn from ``rng`` (the caller owns the seed).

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
