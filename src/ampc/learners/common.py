"""What every learner shares: data splits, training a policy on a data set, saving it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from ampc.data import Dataset, table_arrays
from ampc.learn import TrainConfig, TrainResult, train
from ampc.policy import Policy, save_policy


@dataclass(frozen=True)
class Split:
    """Training and validation arrays (states, controls) of one data set."""

    train_states: np.ndarray
    train_controls: np.ndarray
    val_states: np.ndarray
    val_controls: np.ndarray

    @property
    def sizes(self) -> dict[str, int]:
        return {"train": len(self.train_states), "validation": len(self.val_states)}


def split_by_episode(table: pa.Table, state_names: Sequence[str], control_names: Sequence[str],
                     validation_fraction: float) -> Split:
    """Hold out the last ``validation_fraction`` of each (source, iteration) group's episodes.

    Splitting by episode keeps whole trajectories out of training (the report's 40k + 10k of D0
    and 8k + 2k per DAgger iteration); rows without an episode (-1) are split by row order.
    Failed solves are dropped.
    """
    groups = {}
    src = table.column("source").to_numpy(zero_copy_only=False)
    it = table.column("iteration").to_numpy()
    ep = table.column("episode").to_numpy()
    val = np.zeros(table.num_rows, dtype=bool)
    for key in set(zip(src, it)):
        mask = (src == key[0]) & (it == key[1])
        idx = np.flatnonzero(mask)
        eps = ep[idx]
        if (eps >= 0).all():
            uniq = np.unique(eps)
            n_val = int(round(len(uniq) * validation_fraction))
            held = set(uniq[len(uniq) - n_val:].tolist()) if n_val else set()
            val[idx] = np.isin(eps, list(held))
        else:
            n_val = int(round(len(idx) * validation_fraction))
            if n_val:
                val[idx[len(idx) - n_val:]] = True
        groups[key] = int(mask.sum())
    tr_s, tr_u = table_arrays(table.filter(pa.array(~val)), state_names, control_names)
    va_s, va_u = table_arrays(table.filter(pa.array(val)), state_names, control_names)
    return Split(tr_s, tr_u, va_s, va_u)


def episodes_up_to(dataset: Dataset, episodes: int, prefix: str = "mpc_rollout") -> list[str]:
    """Chunk keys of a collection holding episodes ``[0, episodes)`` (a prefix of a larger one).

    Collections are keyed by episode range, and episode ``i``'s initial state does not depend on
    how many episodes were drawn, so a 400k data set is the first 1600 episodes of a 1400k one.
    """
    keys = []
    for key in dataset.chunk_keys(prefix):
        stop = int(key.rsplit("-", 1)[1])
        if stop <= episodes:
            keys.append(key)
    return keys


def fit(policy: Policy, split: Split, config: TrainConfig, *, log_path: Path | None, progress: bool) -> TrainResult:
    """Train ``policy`` on a split with the one trainer (validation on the held-out episodes)."""
    validation = (split.val_states, split.val_controls) if len(split.val_states) else None
    return train(policy, split.train_states, split.train_controls, config, log_path=log_path,
                 progress=progress, validation=validation)


def save(policy: Policy, directory: Path, *, dataset: Dataset, result: TrainResult, extra: dict | None = None) -> Path:
    """Save a trained policy with its provenance (training data hash, losses) in its sidecar."""
    info = {"training_data": {"path": str(dataset.path), "content_hash": dataset.content_hash},
            "training": {"train_loss": result.train_loss, "val_loss": result.val_loss,
                         "seconds": result.seconds}}
    return save_policy(policy, directory, extra={**info, **(extra or {})})


__all__ = ["Split", "episodes_up_to", "fit", "save", "split_by_episode"]
