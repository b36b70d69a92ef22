"""Initial states inside and outside the training box (SPEC section 3)."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from ampc.plants import Plant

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
