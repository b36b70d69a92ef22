"""The trainer's settings, :class:`TrainConfig`, and the memory they allow; no PyTorch.

The command line reads these defaults and refuses a bad ``[train]`` value at start-up, before
the trainer (:mod:`ampc.learn.trainer`, which needs PyTorch) is imported.
"""

from __future__ import annotations

import math
import re
import typing
from dataclasses import dataclass, fields
from typing import Any, Mapping

from ampc import resources
from ampc.errors import AmpcError

LR_SCHEDULES = ("constant", "cosine", "step")
#: The control terms of the loss (:attr:`TrainConfig.loss`).
LOSSES = ("mse", "l1", "huber")
#: How a data set reaches the trainer (:attr:`TrainConfig.loading`).
LOADINGS = ("auto", "memory", "stream")
#: Why a data set that is streamed cannot have the Jacobian terms, and what to do.
STREAM_NEEDS_MEMORY = ("sobolev_weight and augment_points need the data set in memory, but it is streamed "
                       "(loading = 'stream', or its size is above [train] memory_budget): raise memory_budget or set "
                       "loading = 'memory', or set both to 0")
#: The fields an experiment sets from its own keys (``seed``, ``[data] validation_fraction``),
#: not from its ``[train]`` table.
EXPERIMENT_FIELDS = ("seed", "validation_fraction")


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run.

    :param epochs: passes over the training split (the report uses 5).
    :param batch_size: samples per Adam step.
    :param learning_rate: Adam's initial step size.
    :param lr_schedule: ``"constant"``; ``"cosine"`` (default), which decays per step from
        ``learning_rate`` to ``0.01 * learning_rate`` at the last step; or ``"step"``, which
        multiplies the rate by 0.1 after 50% and again after 75% of the steps.
    :param weight_decay: Adam's L2 penalty on the weights.
    :param validation_fraction: share of the samples held out at random for validation (ignored
        when an explicit validation set is given); 0 disables validation.
    :param seed: seeds the split, the shuffling and torch's global generator.
    :param device: ``"cpu"``, ``"cuda"`` (``"cuda:N"``) or ``"auto"`` (CUDA where PyTorch finds a
        GPU, else the CPU); CUDA asked for where there is none is an error, before any work.
    :param sobolev_weight: ``lambda`` of the Jacobian term ``lambda * mean (J_n - d pi_n/d x_n)^2``
        of Sobolev training, in the policy's normalised coordinates (:mod:`ampc.learn.sobolev`);
        needs the labels' sensitivities (``train(..., jacobians=...)``); 0 (default): plain MSE.
    :param augment_points: first-order augmented samples ``(x + d, clip(u + J d))`` per labelled
        state with a sensitivity (:func:`ampc.learn.sobolev.augment`); 0 (default): none.
    :param augment_radius: radius of the ball of ``d`` in normalised state units (fractions of the
        box's half-widths).
    :param augment_check: how many augmented samples are solved exactly when ``train`` is given the
        teacher (:attr:`TrainResult.augmentation`); 0: none.
    :param augment_tolerance: the largest ``|u_predicted - u_exact|`` (physical control units)
        that :attr:`TrainResult.augmentation` counts as within tolerance.
    :param loss: the control term of the loss, in normalised control units: ``"mse"`` (default,
        the report's), ``"l1"`` (mean absolute error), or ``"huber"`` (squared below
        ``huber_delta``, linear above).  Where nearby states' labels take two manoeuvres (a jump
        of the MPC's control map), the MSE's minimiser is their mean, a control that does
        neither; the absolute error's is their median, one of them.  The validation loss stays
        the MSE, comparable across losses.
    :param huber_delta: the Huber loss's threshold, in normalised control units (the bounds are
        +-1).
    :param max_bad_label_share: the largest share of a data set's labelled rows outside the
        teacher's control bounds (or with a state or label beyond ``label_bound``) that training
        accepts (default 0: such a label is a defect of the teacher or the file; checked as the
        learners read the data, :func:`ampc.learners.common.label_check`).
    :param label_bound: the largest magnitude of a state or a label that is not a defect.
    :param allow_bad_labels: train even beyond ``max_bad_label_share`` (the override is recorded
        in the data set's info).
    :param loading: how a data set reaches the trainer: ``"auto"`` (default) holds it in memory
        where its estimated size (:func:`in_memory_bytes`) fits ``memory_budget``, else streams
        it; ``"memory"`` or ``"stream"`` force one (the training log says which was taken).
    :param memory_budget: the memory the in-memory path may take: a share of the memory
        available when training starts (a value up to 1; default 0.5) or a number of bytes
        (above 1, e.g. ``2e9``).
    :param shuffle_buffer: rows of the streaming path's shuffle buffer: the row groups, read in
        a seeded random order, are mixed in it and the batches drawn from it, so streaming holds
        about this many rows and a row group (at least a batch and a half).
    """

    epochs: int = 5
    batch_size: int = 256
    learning_rate: float = 1e-3
    lr_schedule: str = "cosine"
    weight_decay: float = 0.0
    validation_fraction: float = 0.2
    seed: int = 0
    device: str = "cpu"
    sobolev_weight: float = 0.0
    augment_points: int = 0
    augment_radius: float = 0.01
    augment_check: int = 0
    augment_tolerance: float = 0.05
    loss: str = "mse"
    huber_delta: float = 0.1
    max_bad_label_share: float = 0.0
    label_bound: float = 1e6
    allow_bad_labels: bool = False
    loading: str = "auto"
    memory_budget: float = 0.5
    shuffle_buffer: int = 65536

    def __post_init__(self) -> None:
        problems = []
        if self.epochs < 1:
            problems.append("epochs must be at least 1")
        if self.batch_size < 1:
            problems.append("batch_size must be at least 1")
        if not self.learning_rate > 0:
            problems.append("learning_rate must be positive")
        if self.lr_schedule not in LR_SCHEDULES:
            problems.append(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}")
        if self.weight_decay < 0:
            problems.append("weight_decay must be non-negative")
        if not 0 <= self.validation_fraction < 1:
            problems.append("validation_fraction must be in [0, 1)")
        if not self.sobolev_weight >= 0:
            problems.append("sobolev_weight must be non-negative")
        if self.augment_points < 0 or self.augment_check < 0:
            problems.append("augment_points and augment_check must be non-negative")
        if not (self.augment_radius > 0 and self.augment_tolerance > 0):
            problems.append("augment_radius and augment_tolerance must be positive")
        if self.loss not in LOSSES:
            problems.append(f"loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if not self.huber_delta > 0:
            problems.append("huber_delta must be positive")
        if not 0 <= self.max_bad_label_share <= 1:
            problems.append("max_bad_label_share must be in [0, 1]")
        if not (self.label_bound > 0 and math.isfinite(self.label_bound)):
            problems.append("label_bound must be a positive finite number")
        if not re.fullmatch(r"cpu|auto|cuda(:\d+)?", str(self.device)):
            problems.append(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {self.device!r}")
        if self.loading not in LOADINGS:
            problems.append(f"loading must be one of {', '.join(LOADINGS)}, got {self.loading!r}")
        if not (self.memory_budget > 0 and math.isfinite(self.memory_budget)):
            problems.append("memory_budget must be a positive share (up to 1) or a number of bytes")
        if self.shuffle_buffer < 1:
            problems.append("shuffle_buffer must be at least 1")
        if problems:
            raise AmpcError("training config: " + "; ".join(problems))


def available_memory() -> int:
    """Bytes this process may still take (:func:`ampc.resources.available_memory`; 2 GiB where
    the machine does not say)."""
    found = resources.available_memory()
    return 2**31 if found is None else found


def memory_budget_bytes(config: TrainConfig, available: int | None = None) -> int:
    """:attr:`TrainConfig.memory_budget` in bytes (a share of ``available``, by default
    :func:`available_memory`, or the bytes given)."""
    if config.memory_budget > 1:
        return int(config.memory_budget)
    return int(config.memory_budget * (available_memory() if available is None else available))


def in_memory_bytes(rows: int, table_bytes: int, width: int) -> int:
    """The estimated peak memory of training on ``rows`` rows in memory: the Arrow table
    (``table_bytes`` uncompressed), the float64 arrays of its ``width`` input and control
    columns, their shuffled copies and the float32 tensors made of them."""
    return int(table_bytes + rows * width * (8 + 8 + 8 + 4))


def _well_typed(value: Any, hint: Any) -> bool:
    if isinstance(value, bool):
        return hint is bool
    if hint is float:
        return isinstance(value, (int, float))
    return hint in (int, str) and isinstance(value, hint)


def check_train_table(raw: Mapping[str, Any]) -> None:
    """Refuse, without PyTorch, a ``[train]`` table whose values :class:`TrainConfig` refuses.

    Only a table of known keys with values of their fields' types is checked here; any other is
    left to the experiment's reader (:mod:`ampc.run.config`), which names the key and the type.
    :raises AmpcError: TrainConfig's one line.
    """
    hints = typing.get_type_hints(TrainConfig)
    known = {f.name for f in fields(TrainConfig) if f.init and f.name not in EXPERIMENT_FIELDS}
    if not isinstance(raw, Mapping) or not all(k in known and _well_typed(v, hints[k]) for k, v in raw.items()):
        return
    TrainConfig(**raw)
