"""What every learner shares: data splits, training a policy on a data set, saving it."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from ampc.data import Dataset, table_arrays, table_parameter_arrays
from ampc.data.checks import LabelCheckConfig, LabelChecker
from ampc.data.schema import table_jacobians
from ampc.errors import AmpcError
from ampc.learn import TrainConfig, TrainResult, train, train_stream
from ampc.learn.config import STREAM_NEEDS_MEMORY, in_memory_bytes, memory_budget_bytes
from ampc.learners.streaming import DatasetStream, held_out_episodes, held_out_rows
from ampc.plants import Plant
from ampc.policy import Policy, save_policy

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Split:
    """Training and validation arrays (states, controls) of one data set.

    :param train_states: ``(n, nx)`` training states.
    :param train_controls: ``(n, nu)`` their labels.
    :param val_states: validation states.
    :param val_controls: their labels.
    :param train_params: ``(n, np)`` the parameters the training states were labelled with
        (``None``: an OCP without parameters).
    :param val_params: the validation states' parameters.
    :param train_jacobians: ``(n, nu, nx)`` the training labels' sensitivities ``du0*/dx0``
        (``nan`` rows: degenerate, none), for the trainer's Jacobian term; ``None``: not read.
    """

    train_states: np.ndarray
    train_controls: np.ndarray
    val_states: np.ndarray
    val_controls: np.ndarray
    train_params: np.ndarray | None = None
    val_params: np.ndarray | None = None
    train_jacobians: np.ndarray | None = None

    def inputs(self, part: str) -> np.ndarray:
        """The network's inputs of ``part`` (``train`` or ``val``): the states, or ``[x, p]``."""
        states, params = getattr(self, f"{part}_states"), getattr(self, f"{part}_params")
        return states if params is None else np.hstack([states, params])

    @property
    def sizes(self) -> dict[str, int]:
        return {"train": len(self.train_states), "validation": len(self.val_states)}


def label_check(config: TrainConfig, plant: Plant) -> LabelChecker:
    """The check of a data set's labels before training with ``config`` (:mod:`ampc.data.checks`):
    the teacher's control bounds of ``plant``, and the ``[train]`` thresholds."""
    return LabelChecker.for_plant(plant, LabelCheckConfig(max_bad_share=config.max_bad_label_share,
                                                          bound=config.label_bound, allow=config.allow_bad_labels))


def needs_jacobians(config: TrainConfig) -> bool:
    """Whether training with ``config`` needs the labels' sensitivities (the Jacobian term of
    Sobolev training, or first-order augmentation): then the teacher labels with them."""
    return config.sobolev_weight > 0 or config.augment_points > 0


def split_by_episode(table: pa.Table, state_names: Sequence[str], control_names: Sequence[str],
                     validation_fraction: float, parameter_names: Sequence[str] = (), *,
                     jacobians_of: Plant | None = None) -> Split:
    """Hold out the last ``validation_fraction`` of each (source, iteration) group's episodes.

    Splitting by episode keeps whole trajectories out of training (the report's 40k + 10k of D0
    and 8k + 2k per DAgger iteration); rows without an episode (-1) are split by row order.
    Failed solves are dropped.  With ``parameter_names`` the split carries those columns too;
    with ``jacobians_of`` (the data set's plant) the training rows' sensitivity columns as
    :attr:`Split.train_jacobians` (a data set without them: one line, what to do).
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
            val[idx] = np.isin(eps, list(held_out_episodes(eps, validation_fraction)))
        else:
            n_val = held_out_rows(len(idx), validation_fraction)
            if n_val:
                val[idx[len(idx) - n_val:]] = True
        groups[key] = int(mask.sum())
    train_jacobians = None
    if jacobians_of is not None:
        train_jacobians = _successful_jacobians(table.filter(pa.array(~val)), jacobians_of)
    if parameter_names:
        tr_s, tr_p, tr_u = table_parameter_arrays(table.filter(pa.array(~val)), state_names, parameter_names,
                                                  control_names)
        va_s, va_p, va_u = table_parameter_arrays(table.filter(pa.array(val)), state_names, parameter_names,
                                                  control_names)
        return Split(tr_s, tr_u, va_s, va_u, train_params=tr_p, val_params=va_p, train_jacobians=train_jacobians)
    tr_s, tr_u = table_arrays(table.filter(pa.array(~val)), state_names, control_names)
    va_s, va_u = table_arrays(table.filter(pa.array(val)), state_names, control_names)
    return Split(tr_s, tr_u, va_s, va_u, train_jacobians=train_jacobians)


def _successful_jacobians(table: pa.Table, plant: Plant) -> np.ndarray:
    """The sensitivities of ``table``'s successful rows, in the order :func:`table_arrays` keeps them."""
    if table.num_rows:
        ok = np.asarray(table.column("solver_status").to_numpy(zero_copy_only=False) == "ok")
        table = table.filter(pa.array(ok))
    return table_jacobians(table, plant)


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


def training_data(dataset: Dataset, plant: Plant, config: TrainConfig, validation_fraction: float,
                  parameter_names: Sequence[str] = (), *, keys: Sequence[str] | None = None,
                  max_iteration: int | None = None) -> Split | DatasetStream:
    """The training and validation rows of ``dataset`` (its ``keys``; rows of ``iteration <=
    max_iteration``), split by episode (:func:`split_by_episode`) and checked (:func:`label_check`):
    a :class:`Split` in memory where the estimated size (:func:`ampc.learn.config.in_memory_bytes`)
    fits :attr:`TrainConfig.memory_budget` (or ``loading = "memory"``), else a
    :class:`~ampc.learners.streaming.DatasetStream` (or ``loading = "stream"``); :func:`fit` trains
    on either."""
    groups = dataset.row_groups(keys)
    width = len(plant.state_names) + len(parameter_names) + len(plant.control_names)
    need = in_memory_bytes(sum(g.rows for g in groups), sum(g.bytes for g in groups), width)
    budget = memory_budget_bytes(config)
    stream = config.loading == "stream" or (config.loading == "auto" and need > budget)
    log.info("ampc: %s: about %.0f MB in memory, budget %.0f MB: training %s", dataset.path, need / 1e6,
             budget / 1e6, "streamed a row group at a time" if stream else "in memory")
    check = label_check(config, plant)
    if stream:
        if needs_jacobians(config):
            raise AmpcError(STREAM_NEEDS_MEMORY)
        return DatasetStream(dataset, plant.state_names, plant.control_names, validation_fraction, parameter_names,
                             keys=keys, max_iteration=max_iteration, seed=config.seed, check=check)
    table = dataset.table(keys=keys, check=check)
    if max_iteration is not None:
        table = table.filter(pa.array(table.column("iteration").to_numpy() <= max_iteration))
    return split_by_episode(table, plant.state_names, plant.control_names, validation_fraction, parameter_names,
                            jacobians_of=plant if needs_jacobians(config) else None)


def fit(policy: Policy, split: Split | DatasetStream, config: TrainConfig, *, log_path: Path | None,
        progress: bool, teacher: object | None = None) -> TrainResult:
    """Train ``policy`` on a split with the one trainer (validation on the held-out episodes);
    with parameters the network's inputs are ``[x, p]``; with the split's Jacobians the trainer
    gets them (Sobolev training; ``teacher`` checks augmented samples).  A
    :class:`~ampc.learners.streaming.DatasetStream` is trained on as it is read
    (:func:`ampc.learn.train_stream`)."""
    if isinstance(split, DatasetStream):
        return train_stream(policy, split, config, log_path=log_path, progress=progress)
    validation = (split.inputs("val"), split.val_controls) if len(split.val_states) else None
    if split.train_jacobians is None:
        return train(policy, split.inputs("train"), split.train_controls, config, log_path=log_path,
                     progress=progress, validation=validation)
    return train(policy, split.inputs("train"), split.train_controls, config, log_path=log_path,
                 progress=progress, validation=validation, jacobians=split.train_jacobians, teacher=teacher)


def save(policy: Policy, directory: Path, *, dataset: Dataset, result: TrainResult | None,
         extra: dict | None = None) -> Path:
    """Save a trained policy with its provenance (training data hash, losses) in its sidecar."""
    info: dict = {"training_data": {"path": str(dataset.path), "content_hash": dataset.content_hash}}
    if result is not None:
        info["training"] = {"train_loss": result.train_loss, "val_loss": result.val_loss, "seconds": result.seconds}
    return save_policy(policy, directory, extra={**info, **(extra or {})})


__all__ = ["Split", "episodes_up_to", "fit", "label_check", "needs_jacobians", "save",
           "split_by_episode", "training_data"]
