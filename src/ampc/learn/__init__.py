"""Learning: the single trainer behind BC, BC with perturbation and DAgger.

The names load on first use: :mod:`ampc.learn.config` (the trainer's settings) needs no PyTorch,
so the command line checks a ``[train]`` table before the trainer is imported.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ampc.imports import lazy_exports

if TYPE_CHECKING:
    from ampc.learn.config import LOADINGS, LR_SCHEDULES, TrainConfig  # noqa: F401
    from ampc.learn.trainer import LOG_COLUMNS, Stream, TrainResult, resolve_device, train, train_stream  # noqa: F401

_HOMES = {
    **dict.fromkeys(("LOADINGS", "LR_SCHEDULES", "TrainConfig"), "config"),
    **dict.fromkeys(("LOG_COLUMNS", "Stream", "TrainResult", "resolve_device", "train", "train_stream"), "trainer"),
}

__all__ = sorted(_HOMES)
__getattr__, __dir__ = lazy_exports(__name__, _HOMES)
