"""The one trainer every learner uses: Adam, MSE on normalised controls.

States and labels are normalised once with the policy's boxes and kept as tensors on the
training device; each epoch draws a permutation from a seeded :class:`torch.Generator` and slices
mini-batches from it, so the same seed (and the same starting weights) gives the same weights.
"""

from __future__ import annotations

import csv
import math
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol

import numpy as np
import torch

from ampc.errors import AmpcError, DataError
from ampc.learn.config import LOSSES, LR_SCHEDULES, STREAM_NEEDS_MEMORY, TrainConfig
from ampc.policy.mlp import Policy

#: The columns of the training log; ``loading`` says how the data reached the trainer
#: (:attr:`TrainResult.loading`).
LOG_COLUMNS = ("epoch", "train_loss", "val_loss", "lr", "seconds", "loading")
#: Cosine decay ends at this fraction of the initial learning rate.
COSINE_FLOOR = 0.01
_EVAL_CHUNK = 65536

__all__ = ["COSINE_FLOOR", "LOG_COLUMNS", "LOSSES", "LR_SCHEDULES", "TrainConfig", "Stream", "TrainResult",
           "resolve_device", "train", "train_stream"]

@dataclass(frozen=True)
class TrainResult:
    """What a training run reports.

    :param history: one dict per epoch with the keys of :data:`LOG_COLUMNS`.
    :param train_loss: mean training loss (normalised units; the MSE unless :attr:`TrainConfig.loss` says otherwise, plus the Sobolev term) over the last epoch's batches.
    :param val_loss: validation MSE after the last epoch, or ``None`` without validation.
    :param seconds: wall time of the whole run.
    :param augmentation: the exact solves of a sample of the augmented samples
        (:class:`ampc.learn.sobolev.AugmentationCheck`), or ``None`` without them.
    :param augmented: how many augmented samples were trained on.
    :param loading: how the data reached the trainer: ``"memory"`` (held as tensors) or
        ``"stream"`` (read a row group at a time, :func:`train_stream`).
    :param peak_rows: the most training rows the trainer held at once (all of them in memory;
        streaming: the shuffle buffer with the row group being added).
    """

    history: list[dict] = field(default_factory=list)
    train_loss: float = math.nan
    val_loss: float | None = None
    seconds: float = 0.0
    augmentation: object | None = None
    augmented: int = 0
    loading: str = "memory"
    peak_rows: int = 0


def resolve_device(name: str) -> torch.device:
    """The torch device for ``name``, or an :class:`AmpcError` if it cannot be used.

    :param name: e.g. ``"cpu"``, ``"cuda"``, ``"cuda:1"``, or ``"auto"``: CUDA where PyTorch
        finds a GPU, else the CPU.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise AmpcError(f"unknown training device {name!r}: use 'cpu', 'cuda' or 'auto'") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise AmpcError(f"training device {name!r} asked for, but CUDA is not available here; "
                            "set [train] device = 'cpu' or 'auto' (e.g. --set train.device=auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise AmpcError(f"training device {name!r} does not exist "
                            f"({torch.cuda.device_count()} CUDA device(s)); use 'cuda' or 'auto'")
    elif device.type != "cpu":
        raise AmpcError(f"training device {name!r} is not supported: use 'cpu', 'cuda' or 'auto'")
    return device


def _check_pair(policy: Policy, states: np.ndarray, controls: np.ndarray, label: str) -> None:
    nx, nu = policy.spec.n_inputs, policy.spec.output_width  # [x, p] with parameters; a sequence policy's targets: N * nu
    if states.ndim != 2 or states.shape[1] != nx:
        what = "states" if nx == policy.spec.nx else "inputs [states, params]"
        raise DataError(f"{label} {what} must have shape (n, {nx}), got {states.shape}")
    if controls.ndim != 2 or controls.shape[1] != nu:
        raise DataError(f"{label} controls must have shape (n, {nu}), got {controls.shape}")
    if len(states) != len(controls):
        raise DataError(f"{label}: {len(states)} states but {len(controls)} controls")
    if not (np.isfinite(states).all() and np.isfinite(controls).all()):
        raise DataError(f"{label} states and controls must be finite (found NaN or inf)")


def _lr_factor(schedule: str, step: int, total: int) -> float:
    frac = step / max(total - 1, 1)
    if schedule == "cosine":
        return COSINE_FLOOR + (1 - COSINE_FLOOR) * 0.5 * (1 + math.cos(math.pi * frac))
    if schedule == "step":
        return 1.0 if frac < 0.5 else 0.1 if frac < 0.75 else 0.01
    return 1.0


@contextmanager
def _numerics() -> Iterator[None]:
    """Deterministic kernels, and denormals flushed to zero while training.

    Adam's first moment of weights that stop receiving gradient (dead ReLU units) decays into
    the float32 denormal range, where CPU arithmetic is ~60x slower; flushing them keeps epochs
    at a constant speed.  torch has no getter for the flag, so it is reset to off (the default).
    """
    previous = torch.are_deterministic_algorithms_enabled()
    previous_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
        torch.use_deterministic_algorithms(previous, warn_only=previous_warn)


def _adam(policy: Policy, config: TrainConfig) -> torch.optim.Adam:
    """Adam, with the fused kernel (one pass over all weights) where this torch has it."""
    kwargs = {"lr": config.learning_rate, "weight_decay": config.weight_decay}
    try:
        return torch.optim.Adam(policy.parameters(), fused=True, **kwargs)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(policy.parameters(), **kwargs)


@torch.no_grad()
def _mse(policy: Policy, x: torch.Tensor, z: torch.Tensor) -> float:
    total = torch.zeros((), dtype=torch.float64, device=x.device)
    for i in range(0, len(x), _EVAL_CHUNK):
        err = policy.forward_normalised(x[i:i + _EVAL_CHUNK]) - z[i:i + _EVAL_CHUNK]
        total += err.double().pow(2).sum()
    return float(total) / z.numel()


def _progress(enabled: bool, total: int):
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    return Progress(TextColumn("[bold]training[/] {task.description}"), BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(),
                    disable=not enabled, transient=False)


def _control_loss(config: TrainConfig) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The control term of :attr:`TrainConfig.loss`, a mean over rows and controls."""
    if config.loss == "l1":
        return torch.nn.functional.l1_loss
    if config.loss == "huber":
        delta = config.huber_delta
        return lambda out, target: torch.nn.functional.huber_loss(out, target, delta=delta)
    return torch.nn.functional.mse_loss


class Stream(Protocol):
    """What :func:`train_stream` reads: a data set too large for memory, a block at a time.

    Blocks are ``(inputs, controls)`` float64 arrays in physical units (the inputs ``[x, p]`` for
    a policy with parameters), as :func:`train` takes them whole.
    """

    #: the training rows (the blocks of an epoch hold exactly these).
    train_rows: int

    def train_blocks(self, epoch: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The training rows of epoch ``epoch`` (1, 2, ...): every one once, in an order of blocks
        that the source draws from its seed and the epoch."""

    def validation_blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The validation rows (none: no block), in a fixed order."""


def _tensors(policy: Policy, dtype: torch.dtype, device: torch.device,
             x: np.ndarray, u: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs and labels in the policy's normalised units, as tensors on ``device``."""
    nx = policy.spec.nx
    normalised = policy.normalise_inputs(x[:, :nx], x[:, nx:]) if policy.spec.np else policy.normalise_states(x)
    xn = torch.as_tensor(normalised, dtype=dtype).to(device)
    zn = torch.as_tensor(policy.normalise_controls(u), dtype=dtype).to(device)
    return xn, zn


def train(
    policy: Policy,
    states: np.ndarray,
    controls: np.ndarray,
    config: TrainConfig = TrainConfig(),
    *,
    log_path: Path | None = None,
    progress: bool = True,
    validation: tuple[np.ndarray, np.ndarray] | None = None,
    jacobians: np.ndarray | None = None,
    teacher: object | None = None,
) -> TrainResult:
    """Fit ``policy`` (fresh or already trained: it is fine-tuned in place) to labelled states.

    The loss is the MSE (or :attr:`TrainConfig.loss`) between the unsaturated network output and
    the labels, both in normalised control units (the bounds map to +-1), averaged over controls.
    The data are held in memory; :func:`train_stream` reads a data set larger than memory.

    :param policy: the policy to train; it ends in eval mode on the device it started on.
    :param states: ``(n, nx)`` states in physical units; for a policy with parameters the
        inputs ``[x, p]`` ``(n, nx + np)``.
    :param controls: ``(n, nu)`` MPC labels in physical units (a sequence policy's: the
        sequences ``(n, N * nu)``, step-major, :attr:`ampc.policy.PolicySpec.output_width` wide).
    :param config: training settings.
    :param log_path: if given, a CSV with one row per epoch (:data:`LOG_COLUMNS`), written as
        training goes.
    :param progress: show a Rich progress bar over the batches of all epochs.
    :param validation: an explicit ``(states, controls)`` validation set; then all of ``states``
        is used for training and ``config.validation_fraction`` is ignored.
    :param jacobians: ``(n, nu, nx)`` the labels' sensitivities ``du0*/dx0`` (``nan`` rows: none),
        for ``config.sobolev_weight`` and ``config.augment_points``.
    :param teacher: solves ``config.augment_check`` of the augmented samples exactly.
    :raises DataError: on malformed data.  :raises AmpcError: on an unavailable device.
    """
    started = time.perf_counter()
    states = np.asarray(states, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    _check_pair(policy, states, controls, "training")
    sobolev = config.sobolev_weight > 0 or config.augment_points > 0
    if sobolev:
        if jacobians is None:
            raise DataError("sobolev_weight and augment_points need the labels' sensitivities (train(..., "
                            "jacobians=...) from MPCTeacher(..., sensitivities=True)); pass them, or set both to 0 in "
                            "[train]")
        jacobians = np.asarray(jacobians, dtype=np.float64)
        nu, nx = policy.spec.nu, policy.spec.nx
        if jacobians.shape != (len(states), nu, nx):
            raise DataError(f"jacobians must have shape ({len(states)}, {nu}, {nx}), got {jacobians.shape}")
    device = resolve_device(config.device)
    dtype = next(policy.parameters()).dtype
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)

    def tensors(x: np.ndarray, u: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        return _tensors(policy, dtype, device, x, u)

    j_train: np.ndarray | None = None
    if validation is not None:
        vx, vu = (np.asarray(a, dtype=np.float64) for a in validation)
        _check_pair(policy, vx, vu, "validation")
        (x_train, z_train), (x_val, z_val) = tensors(states, controls), tensors(vx, vu)
        train_part = (states, controls, jacobians)
    else:
        n_val = int(round(len(states) * config.validation_fraction))
        if config.validation_fraction > 0 and len(states) > 1:
            n_val = min(max(n_val, 1), len(states) - 1)
        order = torch.randperm(len(states), generator=generator).numpy()
        x_all, z_all = tensors(states[order], controls[order])
        x_train, z_train = x_all[n_val:], z_all[n_val:]
        x_val, z_val = x_all[:n_val], z_all[:n_val]
        train_part = (states[order][n_val:], controls[order][n_val:],
                      None if jacobians is None else jacobians[order][n_val:])
    augmentation, augmented = None, 0
    jacobian_term = None
    if sobolev:
        from ampc.learn import sobolev as _sobolev

        sx, su, j_train = train_part
        if config.augment_points > 0:
            rng = np.random.default_rng([config.seed, 17])
            ax, au, aj = _sobolev.augment(policy, sx, su, j_train, points=config.augment_points,
                                          radius=config.augment_radius, rng=rng)
            if teacher is not None and config.augment_check > 0:
                augmentation = _sobolev.check_augmentation(teacher, ax, au, samples=config.augment_check,
                                                           tolerance=config.augment_tolerance, rng=rng)
            xa, za = tensors(ax, au)
            x_train, z_train = torch.cat([x_train, xa]), torch.cat([z_train, za])
            j_train, augmented = np.concatenate([j_train, aj]), len(ax)
        jn = _sobolev.normalised_jacobians(policy, j_train)
        j_mask = torch.as_tensor(np.all(np.isfinite(jn.reshape(len(jn), -1)), axis=1), dtype=dtype).to(device)
        j_target = torch.as_tensor(np.nan_to_num(jn), dtype=dtype).to(device)
        if config.sobolev_weight > 0:
            def jacobian_term(xb: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
                diff = (_sobolev.network_jacobian(policy, xb) - j_target[idx]).pow(2)
                per_row = diff.flatten(1).mean(dim=1) * j_mask[idx]
                return config.sobolev_weight * per_row.sum() / len(idx)
    n = len(x_train)
    if n == 0:
        raise DataError("no training samples: the data set is empty")

    def batches(epoch: int) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        perm = torch.randperm(n, generator=generator).to(device)
        for i in range(0, n, config.batch_size):
            idx = perm[i:i + config.batch_size]
            yield x_train[idx], z_train[idx], idx

    history = _fit(policy, config, device, n, batches, lambda: _mse(policy, x_val, z_val) if len(x_val) else None,
                   log_path=log_path, progress=progress, loading="memory", extra_loss=jacobian_term)
    return TrainResult(history=history, train_loss=history[-1]["train_loss"],
                       val_loss=history[-1]["val_loss"], seconds=time.perf_counter() - started,
                       augmentation=augmentation, augmented=augmented, loading="memory", peak_rows=n)


def train_stream(policy: Policy, stream: Stream, config: TrainConfig = TrainConfig(), *,
                 log_path: Path | None = None, progress: bool = True) -> TrainResult:
    """Fit ``policy`` as :func:`train` does, on a data set read a block at a time (:class:`Stream`).

    Blocks enter a shuffle buffer of :attr:`TrainConfig.shuffle_buffer` rows; when it is full it is
    shuffled (the seeded generator) and batches are taken from it until half of it is left, to be
    mixed with the next blocks; after the last block the rest is shuffled and taken.  Every row is
    trained on once per epoch, in ``ceil(rows / batch_size)`` steps (all full but the last), so the
    learning-rate schedule is :func:`train`'s.  The same seed and the same source give the same
    weights.  The validation MSE is exact: a pass over the validation blocks.  The Jacobian terms
    (``sobolev_weight``, ``augment_points``) need the data in memory (:func:`train`).
    """
    started = time.perf_counter()
    if config.sobolev_weight > 0 or config.augment_points > 0:
        raise AmpcError(STREAM_NEEDS_MEMORY)
    n = int(stream.train_rows)
    if n == 0:
        raise DataError("no training samples: the data set is empty")
    device = resolve_device(config.device)
    dtype = next(policy.parameters()).dtype
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    peak = 0

    def blocks(source: Iterator[tuple[np.ndarray, np.ndarray]], label: str) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        for x, u in source:
            x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
            _check_pair(policy, x, u, label)
            yield _tensors(policy, dtype, device, x, u)

    def batches(epoch: int) -> Iterator[tuple[torch.Tensor, torch.Tensor, None]]:
        nonlocal peak
        xs, zs, held, seen = [], [], 0, 0
        keep = config.shuffle_buffer // 2
        for xb, zb in blocks(stream.train_blocks(epoch), "training"):
            xs.append(xb)
            zs.append(zb)
            held += len(xb)
            seen += len(xb)
            peak = max(peak, held)
            if held < config.shuffle_buffer:
                continue
            x, z = torch.cat(xs), torch.cat(zs)
            perm = torch.randperm(held, generator=generator).to(device)
            take = (held - keep) // config.batch_size * config.batch_size
            for i in range(0, take, config.batch_size):
                idx = perm[i:i + config.batch_size]
                yield x[idx], z[idx], None
            xs, zs, held = [x[perm[take:]]], [z[perm[take:]]], held - take
        if seen != n:
            raise DataError(f"the stream gave {seen} training rows in epoch {epoch}, not the {n} it announced")
        if held:
            x, z = torch.cat(xs), torch.cat(zs)
            perm = torch.randperm(held, generator=generator).to(device)
            for i in range(0, held, config.batch_size):
                idx = perm[i:i + config.batch_size]
                yield x[idx], z[idx], None

    def validate() -> float | None:
        total, count = 0.0, 0
        for xv, zv in blocks(stream.validation_blocks(), "validation"):
            total += _mse(policy, xv, zv) * zv.numel()
            count += zv.numel()
        return total / count if count else None

    history = _fit(policy, config, device, n, batches, validate, log_path=log_path, progress=progress,
                   loading="stream")
    return TrainResult(history=history, train_loss=history[-1]["train_loss"], val_loss=history[-1]["val_loss"],
                       seconds=time.perf_counter() - started, loading="stream", peak_rows=peak)


def _fit(policy: Policy, config: TrainConfig, device: torch.device, n: int,
         batches: Callable[[int], Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]]],
         validate: Callable[[], float | None], *, log_path: Path | None, progress: bool, loading: str,
         extra_loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> list[dict]:
    """The epochs of Adam over ``batches(epoch)`` (``(inputs, labels, indices)``, ``n`` rows an
    epoch), with the schedule, the log and the progress bar; the policy ends on its own device."""
    home = next(policy.parameters()).device
    policy.to(device).train()
    optimiser = _adam(policy, config)
    control_loss = _control_loss(config)
    steps_per_epoch = math.ceil(n / config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: _lr_factor(config.lr_schedule, s, total_steps))
    history: list[dict] = []
    with ExitStack() as stack:
        stack.enter_context(_numerics())
        bar = stack.enter_context(_progress(progress, total_steps))
        task = bar.add_task(f"epoch 1/{config.epochs}", total=total_steps)
        writer = None
        if log_path is not None:
            Path(log_path).parent.mkdir(parents=True, exist_ok=True)
            fh = stack.enter_context(open(log_path, "w", newline=""))
            writer = csv.DictWriter(fh, fieldnames=LOG_COLUMNS)
            writer.writeheader()
        for epoch in range(1, config.epochs + 1):
            t0 = time.perf_counter()
            policy.train()
            running = torch.zeros((), dtype=torch.float64, device=device)
            for xb, zb, idx in batches(epoch):
                loss = control_loss(policy.forward_normalised(xb), zb)
                if extra_loss is not None:
                    loss = loss + extra_loss(xb, idx)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                lr = optimiser.param_groups[0]["lr"]
                optimiser.step()
                scheduler.step()
                running += loss.detach().double() * len(xb)
                bar.advance(task)
            policy.eval()
            row = {"epoch": epoch, "train_loss": float(running) / n, "val_loss": validate(),
                   "lr": lr, "seconds": time.perf_counter() - t0, "loading": loading}
            history.append(row)
            if writer is not None:
                writer.writerow({k: "" if v is None else v for k, v in row.items()})
                fh.flush()
            val_text = "-" if row["val_loss"] is None else f"{row['val_loss']:.3g}"
            bar.update(task, description=f"epoch {min(epoch + 1, config.epochs)}/{config.epochs} "
                                         f"train {row['train_loss']:.3g} val {val_text}")
    policy.to(home).eval()
    return history
