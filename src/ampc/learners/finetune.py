"""Closed-loop fine-tuning of a policy (differentiable predictive control).

A policy trained by imitation (BC, DAgger) is fine-tuned on the *closed-loop* objective of
H-step rollouts of the plant's differentiable model (:mod:`ampc.plants.differentiable`), as in
neuromancer's DPC and in Zhao & Han (arXiv 2211.15930: supervised pre-training, then closed-loop
fine-tuning).  From a batch of start states ``x_0`` (each with its OCP parameters ``p``, constant
in its rollout) the objective of one rollout is::

    J(x_0, p) = sum_{k<H} l(x_k, u_k, p) + V(x_H, p)                    (the OCP's costs)
              + sum_{k=1..H} sum_i  q_b s_ik^2 + l_b s_ik                (the state box B)
              + sum_{k=1..H} sum_i [after entry] (q_e e_ik^2 + l_e e_ik) (the envelope 1.05 x B)
              + sum of q_b s^2 + l_b s over the rows of every path constraint h(x, u, p) <= 0
    u_k = clip(pi(x_k, p), u_low, u_high),   x_{k+1} = F(x_k, u_k, p)

with ``s`` a coordinate's distance outside B, ``e`` outside the success envelope (counted once
the rollout has been in B, as the success criterion does; the first step in B is found on
the trajectory and held fixed) and the path constraints' violations ``max(0, h)`` at the stages
the OCP applies them (a row on the state skips the measured ``x_0`` unless ``stages="all"``; a
row on the control holds at k = 0..H-1; with ``terminal`` the rows without ``u`` also hold on
``x_H`` as ``h(x_H, 0, p)``).  Box and path penalties take :attr:`FinetuneConfig.box_quadratic`
and :attr:`FinetuneConfig.box_linear` (the default OCP's ``1e3 s^2 + 1e2 s``) whether the OCP's
box or constraint is soft or hard; an OCP with ``state_bounds="none"`` has no box term.

A training step minimises ``mean_batch J + lambda * imitation``, the imitation term being the
trainer's MSE (:func:`ampc.learn.train`) on a batch of the labelled data set: the unsaturated
network output against the labels, both in normalised control units (the bounds are +-1),
averaged over rows and controls.

Training follows a horizon curriculum (:attr:`FinetuneConfig.horizons`): each stage draws its
pool of start states -- a mix of the data set's states, uniform samples of ``uniform_scale`` x B
and the falsifier's failing starts (:func:`ampc.falsifier.falsify` on the current policy:
policy rollouts only, no MPC solve) -- and makes ``epochs`` passes over it in mini-batches
(Adam, one optimiser for the whole run, gradients clipped by norm).

The plant runs in float64 (the :class:`~ampc.plants.differentiable.TorchPlantStep` reproduces
:meth:`ampc.plants.Plant.step` to rounding), the policy in the dtype of its weights.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import casadi as ca
import numpy as np
import torch

from ampc.data.sampling import REGIONS, sample_parameters
from ampc.errors import AmpcError
from ampc.learners.base import LearnerResult, LearnerSpec, RunContext
from ampc.falsifier import EXIT_SCALE, FalsifierSettings, one_torch_thread
from ampc.ocp import OCP
from ampc.plants import Plant
from ampc.plants.differentiable import TorchFunction, TorchPlantStep
from ampc.policy import Policy

#: Where a stage's start states come from (the keys of :attr:`FinetuneStage.starts`).
START_SOURCES = ("dataset", "uniform", "falsifier")
LR_SCHEDULES = ("constant", "cosine")
#: Cosine decay ends at this fraction of the initial learning rate (as the trainer's).
COSINE_FLOOR = 0.01


class FinetuneError(AmpcError):
    """A fine-tuning problem: settings, an OCP, plant or policy that fine-tuning cannot use."""


@dataclass(frozen=True)
class FinetuneConfig:
    """Closed-loop fine-tuning (see the module docstring for the objective).

    :param horizons: the rollout horizon H of each stage of the curriculum, in steps.
    :param epochs: passes over the stage's start states per stage: one number for every stage,
        or one per entry of ``horizons``.
    :param starts: start states drawn per stage (the pool an epoch passes over).
    :param batch_size: rollouts per Adam step.
    :param learning_rate: Adam's initial step size.
    :param lr_schedule: ``"constant"`` or ``"cosine"`` (default: per step, from ``learning_rate``
        to ``0.01 * learning_rate`` at the last step of the last stage).
    :param grad_clip: the gradient's largest norm per step (``None``: not clipped); long rollouts
        through a saturating policy have occasional large gradients.
    :param imitation_weight: ``lambda`` of the imitation term on the labelled data set (0: none;
        ignored without a data set).
    :param imitation_batch: labelled rows per step for the imitation term.
    :param box_quadratic: weight of the squared violation of the state box and of every path
        constraint (the default OCP's: 1e3).
    :param box_linear: weight of the violation (the default OCP's: 1e2).
    :param envelope_scale: the success envelope, a multiple of the box (the success criterion's: 1.05).
    :param envelope_quadratic: weight of the squared violation of the envelope, after the rollout
        has entered the box (larger than the box's: leaving it fails the episode).
    :param envelope_linear: weight of the envelope's violation.
    :param dataset_share: share of each stage's start states drawn from the data set's states
        (without a data set: from the uniform samples instead).
    :param falsifier_share: share taken by the falsifier's failing starts, searched on the
        current policy at the start of each stage (fewer found: the rest are uniform samples).
    :param uniform_scale: the uniform samples lie in ``uniform_scale`` x B (1.5 reaches the
        outside shell).
    :param falsifier_region: ``inside`` or ``outside``: where the falsifier searches.
    :param falsifier_budget: closed-loop policy rollouts the falsifier spends per stage.
    :param falsifier_steps: episode length of its search (the evaluation's 250 by default).
    :param seed: seeds nothing by itself (the caller's ``rng`` draws everything); recorded in the
        log so that a run layer can derive ``rng = np.random.default_rng(seed)``.
    :param start: as a learner (``ampc finetune --policy RUN``): the run (or policy folder) whose
        policy is fine-tuned; its data set (``RUN/data``) gives the imitation term's labels and
        start states.
    """

    # the curriculum and the optimiser
    horizons: tuple[int, ...] = (5, 10, 20)
    epochs: int | tuple[int, ...] = 20
    starts: int = 2048
    batch_size: int = 256
    learning_rate: float = 1e-4
    lr_schedule: str = "cosine"
    grad_clip: float | None = 10.0
    # the imitation term
    imitation_weight: float = 1.0
    imitation_batch: int = 256
    # the penalties on the box and on the success envelope
    box_quadratic: float = 1e3
    box_linear: float = 1e2
    envelope_scale: float = EXIT_SCALE
    envelope_quadratic: float = 1e4
    envelope_linear: float = 1e3
    # where the rollouts start
    dataset_share: float = 0.5
    falsifier_share: float = 0.0
    uniform_scale: float = 1.0
    falsifier_region: str = "inside"
    falsifier_budget: int = 1024
    falsifier_steps: int = 250
    seed: int = 0
    start: str = ""

    def __post_init__(self) -> None:
        problems = []
        horizons = _int_tuple(self.horizons)
        if horizons is None or not horizons or min(horizons) < 1:
            problems.append(f"horizons must be a non-empty list of whole numbers >= 1, got {self.horizons!r}")
        else:
            object.__setattr__(self, "horizons", horizons)
        epochs = _int_tuple(self.epochs if isinstance(self.epochs, (list, tuple)) else (self.epochs,))
        if epochs is None or not epochs or min(epochs) < 1:
            problems.append(f"epochs must be a whole number >= 1 or one per horizon, got {self.epochs!r}")
        elif horizons and len(epochs) not in (1, len(horizons)):
            problems.append(f"epochs has {len(epochs)} entries for {len(horizons)} horizons: give one number "
                            "or one per horizon")
        else:
            object.__setattr__(self, "epochs", epochs * len(horizons) if len(epochs) == 1 and horizons else epochs)
        for name in ("starts", "batch_size", "imitation_batch", "falsifier_budget", "falsifier_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                problems.append(f"{name} must be a whole number >= 1, got {value!r}")
        if not _positive(self.learning_rate):
            problems.append(f"learning_rate must be positive, got {self.learning_rate!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            problems.append(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.grad_clip is not None and not _positive(self.grad_clip):
            problems.append(f"grad_clip must be positive or none, got {self.grad_clip!r}")
        for name in ("imitation_weight", "box_quadratic", "box_linear", "envelope_quadratic", "envelope_linear"):
            value = getattr(self, name)
            if not (_number(value) and math.isfinite(value) and value >= 0):
                problems.append(f"{name} must be a finite number >= 0, got {value!r}")
        if not (_number(self.envelope_scale) and self.envelope_scale >= 1 and math.isfinite(self.envelope_scale)):
            problems.append(f"envelope_scale must be >= 1, got {self.envelope_scale!r}")
        if not (_number(self.uniform_scale) and self.uniform_scale > 0 and math.isfinite(self.uniform_scale)):
            problems.append(f"uniform_scale must be positive, got {self.uniform_scale!r}")
        shares_ok = True
        for name in ("dataset_share", "falsifier_share"):
            value = getattr(self, name)
            if not (_number(value) and 0 <= value <= 1):
                problems.append(f"{name} must be in [0, 1], got {value!r}")
                shares_ok = False
        if shares_ok and self.dataset_share + self.falsifier_share > 1 + 1e-12:
            problems.append(f"dataset_share + falsifier_share must be at most 1, got "
                            f"{self.dataset_share} + {self.falsifier_share}")
        if self.falsifier_region not in REGIONS:
            problems.append(f"falsifier_region must be inside or outside, got {self.falsifier_region!r}")
        if problems:
            raise FinetuneError("finetune: " + "; ".join(problems))

    @property
    def stages(self) -> list[tuple[int, int]]:
        """``(horizon, epochs)`` of each stage."""
        return list(zip(self.horizons, self.epochs))  # type: ignore[arg-type]


def _number(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _positive(value: object) -> bool:
    return _number(value) and math.isfinite(float(value)) and float(value) > 0  # type: ignore[arg-type]


def _int_tuple(values: object) -> tuple[int, ...] | None:
    try:
        items = tuple(values)  # type: ignore[arg-type]
    except TypeError:
        return None
    if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in items):
        return None
    return tuple(int(v) for v in items)


# ---------------------------------------------------------------------- the problem
def resolve_ocp(ocp_or_teacher: Any) -> OCP:
    """The OCP of ``ocp_or_teacher``: an :class:`~ampc.ocp.OCP`, or a teacher built on one (its
    ``ocp``); else a one-line :class:`FinetuneError` naming why."""
    if isinstance(ocp_or_teacher, OCP):
        return ocp_or_teacher
    ocp = getattr(ocp_or_teacher, "ocp", None)
    if isinstance(ocp, OCP):
        return ocp
    name = getattr(ocp_or_teacher, "name", None) or type(ocp_or_teacher).__name__
    raise FinetuneError(f"fine-tuning needs the OCP's costs and constraints, and teacher {name!r} "
                        f"({type(ocp_or_teacher).__name__}) has no OCP: pass an ampc.ocp.OCP or an MPC teacher built on one")


def _torch_function(fn: ca.Function, what: str) -> TorchFunction:
    try:
        return TorchFunction(fn)
    except AmpcError as exc:
        raise FinetuneError(f"fine-tuning needs {what} in PyTorch: {exc}") from None


def _row_dependence(fn: ca.Function, wrt: int) -> np.ndarray:
    """Which output rows of ``fn(x, u, p)`` depend on its input ``wrt``."""
    args = [ca.SX.sym(f"a{i}", fn.size1_in(i), fn.size2_in(i)) for i in range(fn.n_in())]
    out = fn(*args)
    out = out[0] if isinstance(out, (list, tuple)) else out
    return np.array([bool(ca.depends_on(out[r], args[wrt])) for r in range(out.size1())], dtype=bool)


@dataclass
class _Constraint:
    fn: TorchFunction
    on_state: np.ndarray  # rows that depend on x
    on_control: np.ndarray  # rows that depend on u
    stages: str
    terminal: bool


class ClosedLoopObjective:
    """The fine-tuning objective of the module docstring, built once for an OCP and a plant.

    ``objective(policy, x0, params, horizon)`` rolls out ``horizon`` steps from each row of
    ``x0`` and returns the per-rollout terms as ``(n,)`` float64 tensors (gradients reach the
    policy's weights); :meth:`imitation` is the imitation term on labelled rows.

    :param ocp: gives ``l``, ``V``, the box's kind, the path constraints and the parameters.
    :param settings: the penalty weights and the envelope.
    :param plant: the model rolled out (default: the OCP's plant; another plant with the same
        states, e.g. a mismatched simulator, may stand in for it).
    :raises FinetuneError: when a function has no PyTorch counterpart (an external call, a lookup
        table), the OCP has an input-rate term, or ``plant`` has other states than the OCP's.
    """

    def __init__(self, ocp: OCP, settings: FinetuneConfig, plant: Plant | None = None) -> None:
        plant = ocp.plant if plant is None else plant
        if not isinstance(plant, Plant):
            raise FinetuneError(f"plant must be an ampc.plants.Plant, got a {type(plant).__name__}")
        if ocp.input_rate is not None:
            raise FinetuneError("fine-tuning does not support an OCP with an input-rate term yet (its previous "
                                "control is a state of the label plant); drop input_rate or fine-tune by imitation")
        if tuple(plant.state_names) != tuple(ocp.plant.state_names) or \
                tuple(plant.control_names) != tuple(ocp.plant.control_names):
            raise FinetuneError(f"plant {plant.name!r} has states {list(plant.state_names)} and controls "
                                f"{list(plant.control_names)}, the OCP's plant {ocp.plant.name!r} "
                                f"{list(ocp.plant.state_names)} and {list(ocp.plant.control_names)}: use one plant")
        self.ocp, self.plant, self.settings = ocp, plant, settings
        try:
            self.step = TorchPlantStep(plant, parameter_names=ocp.parameter_names)
        except AmpcError as exc:
            raise FinetuneError(f"fine-tuning needs the discrete map of plant {plant.name!r} in PyTorch: {exc}") from None
        self.stage_cost = _torch_function(ocp.functions["stage_cost"], "the OCP's stage cost l(x, u, p)")
        self.terminal_cost = _torch_function(ocp.functions["terminal_cost"], "the OCP's terminal cost V(x, p)")
        self.constraints = [
            _Constraint(_torch_function(fn, f"constraint {c.name!r}"), _row_dependence(fn, 0), _row_dependence(fn, 1),
                        c.stages, c.terminal)
            for c, fn in zip(ocp.constraints, ocp.functions["constraints"])]
        box = ocp.plant.state_box
        self._box = box
        self._centre = box.mean(axis=1)
        self._half = (box[:, 1] - box[:, 0]) / 2
        self.has_box = ocp.state_bounds != "none"

    # ------------------------------------------------------------------ pieces
    def _penalty(self, s: torch.Tensor, quadratic: float, linear: float) -> torch.Tensor:
        return (quadratic * s * s + linear * s).sum(dim=-1)

    def _outside(self, x: torch.Tensor, scale: float) -> torch.Tensor:
        c = torch.as_tensor(self._centre, dtype=x.dtype)
        h = torch.as_tensor(self._half * scale, dtype=x.dtype)
        return torch.relu(torch.abs(x - c) - h)

    def _path(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, k: int, horizon: int) -> torch.Tensor:
        """The path constraints' penalty at stage ``k`` (``k == horizon``: the terminal rows)."""
        cfg = self.settings
        total = x.new_zeros(len(x))
        for c in self.constraints:
            if k == horizon:
                if not c.terminal:
                    continue
                rows = ~c.on_control
                h = c.fn(x, torch.zeros_like(u), p)
            else:
                rows = np.ones(len(c.on_state), dtype=bool) if (k > 0 or c.stages == "all") else ~c.on_state
                h = c.fn(x, u, p)
            if rows.any():
                s = torch.relu(h[:, torch.as_tensor(np.flatnonzero(rows))])
                total = total + self._penalty(s, cfg.box_quadratic, cfg.box_linear)
        return total

    # ------------------------------------------------------------------ the objective
    def rollout(self, policy: torch.nn.Module, x0: torch.Tensor | np.ndarray, params: torch.Tensor | np.ndarray | None,
                horizon: int) -> dict[str, torch.Tensor]:
        """The closed loop of ``policy`` from ``x0`` ``(n, nx)`` with ``params`` ``(n, np)``:
        ``states`` ``(n, H + 1, nx)``, ``controls`` ``(n, H, nu)`` and the per-rollout terms
        ``cost`` (the OCP's), ``box``, ``envelope``, ``path`` and their sum ``objective``."""
        cfg, ocp = self.settings, self.ocp
        x = torch.as_tensor(x0, dtype=torch.float64).reshape(-1, ocp.nx)
        n = len(x)
        p = (torch.zeros((n, 0), dtype=torch.float64) if params is None or ocp.n_params == 0
             else torch.as_tensor(params, dtype=torch.float64).reshape(n, ocp.n_params))
        weight = next(policy.parameters(), None)
        pdtype = weight.dtype if weight is not None else torch.float64
        parametric = bool(getattr(getattr(policy, "spec", None), "np", 0))
        lo = torch.as_tensor(self.plant.u_low, dtype=torch.float64)
        hi = torch.as_tensor(self.plant.u_high, dtype=torch.float64)
        zero = x.new_zeros(n)
        cost, box, envelope, path = zero, zero, zero, zero
        with torch.no_grad():
            entered = torch.from_numpy(self.ocp.plant.in_box(x.detach().numpy()))
        xs, us = [x], []
        for k in range(horizon + 1):
            if k > 0:  # the state x_k reached: box and envelope (x_0 is measured)
                if self.has_box:
                    box = box + self._penalty(self._outside(x, 1.0), cfg.box_quadratic, cfg.box_linear)
                with torch.no_grad():
                    entered = entered | torch.from_numpy(self.ocp.plant.in_box(x.detach().numpy()))
                env = self._penalty(self._outside(x, cfg.envelope_scale), cfg.envelope_quadratic, cfg.envelope_linear)
                envelope = envelope + torch.where(entered, env, torch.zeros_like(env))
            if k == horizon:
                u = x.new_zeros((n, ocp.nu))
                path = path + self._path(x, u, p, k, horizon) if self.constraints else path
                break
            xp = x.to(pdtype)
            u = policy(xp, p.to(pdtype)) if parametric else policy(xp)
            u = torch.clamp(u.to(torch.float64).reshape(n, ocp.nu), lo, hi)
            cost = cost + self.stage_cost(x, u, p).reshape(n)
            if self.constraints:
                path = path + self._path(x, u, p, k, horizon)
            x = self.step(x, u, p)
            xs.append(x)
            us.append(u)
        cost = cost + self.terminal_cost(x, p).reshape(n)
        return {"states": torch.stack(xs, dim=1), "controls": torch.stack(us, dim=1) if us else x.new_zeros((n, 0, ocp.nu)),
                "cost": cost, "box": box, "envelope": envelope, "path": path,
                "objective": cost + box + envelope + path}

    def __call__(self, policy: torch.nn.Module, x0, params, horizon: int) -> torch.Tensor:
        """The per-rollout objective ``J(x_0, p)`` ``(n,)``."""
        return self.rollout(policy, x0, params, horizon)["objective"]

    @staticmethod
    def imitation(policy: Policy, states: torch.Tensor | np.ndarray, params: torch.Tensor | np.ndarray | None,
                  controls: torch.Tensor | np.ndarray) -> torch.Tensor:
        """The trainer's MSE: ``mean over rows and controls of (z - z_label)^2``, ``z`` the
        unsaturated network output and ``z_label`` the label, in normalised control units."""
        weight = next(policy.parameters())
        x = torch.as_tensor(states).to(weight.dtype)
        p = None if params is None or not policy.spec.np else torch.as_tensor(params).to(weight.dtype)
        z = policy.forward_normalised(policy.normalise_inputs(x, p))
        label = policy.normalise_controls(torch.as_tensor(controls).to(weight.dtype))
        return torch.mean((z - label) ** 2).to(torch.float64)


def closed_loop_objective(policy: Policy, ocp_or_teacher: Any, x0: np.ndarray, *, horizon: int,
                          params: np.ndarray | None = None, settings: FinetuneConfig = FinetuneConfig(),
                          plant: Plant | None = None) -> np.ndarray:
    """The per-rollout fine-tuning objective ``J(x_0, p)`` (no imitation term) as float64 NumPy,
    without gradients: what :func:`finetune` minimises, for reports and tests."""
    objective = ClosedLoopObjective(resolve_ocp(ocp_or_teacher), settings, plant)
    with torch.no_grad():
        return objective(policy, np.asarray(x0, dtype=float), params, int(horizon)).numpy()


# ---------------------------------------------------------------------- the log
@dataclass(frozen=True)
class FinetuneStage:
    """One stage of the curriculum.

    :ivar horizon: its rollout horizon.
    :ivar epochs: passes over its start states.
    :ivar starts: how many start states came from each source (:data:`START_SOURCES`).
    :ivar falsifier: the falsifier's summary (:meth:`ampc.falsifier.Falsification.summary`),
        ``None`` when it did not run.
    """

    horizon: int
    epochs: int
    starts: dict
    falsifier: dict | None = None


@dataclass(frozen=True)
class FinetuneLog:
    """What :func:`finetune` did.

    :ivar history: one row per epoch: ``stage``, ``horizon``, ``epoch`` (within the stage),
        ``objective`` (mean per step of ``mean J + lambda * imitation``), ``cost``, ``box``,
        ``envelope``, ``path`` (means of the rollout terms), ``imitation``, ``skipped`` (steps
        whose objective was not finite: no update), ``lr`` (at the epoch's end) and ``seconds``.
    :ivar stages: one :class:`FinetuneStage` per stage.
    :ivar seconds: wall time of the whole run.
    :ivar settings: the settings, as a dict.
    """

    history: list = field(default_factory=list)
    stages: list = field(default_factory=list)
    seconds: float = 0.0
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"history": list(self.history), "stages": [s.__dict__ for s in self.stages],
                "seconds": self.seconds, "settings": self.settings}


# ---------------------------------------------------------------------- data
@dataclass(frozen=True)
class _Labelled:
    states: np.ndarray
    params: np.ndarray  # (n, np); (n, 0) without parameters
    controls: np.ndarray


def _labelled(dataset: Any, ocp: OCP) -> _Labelled | None:
    """The labelled rows of ``dataset``: an :class:`ampc.data.Dataset` (successful solves), or a
    tuple ``(states, controls)`` / ``(states, params, controls)`` of arrays."""
    if dataset is None:
        return None
    names = ocp.parameter_names
    if hasattr(dataset, "parameter_arrays") and hasattr(dataset, "state_names"):
        if list(dataset.state_names) != list(ocp.plant.state_names) or \
                list(dataset.control_names) != list(ocp.plant.control_names):
            raise FinetuneError(f"the data set's states {list(dataset.state_names)} and controls "
                                f"{list(dataset.control_names)} are not those of plant {ocp.plant.name!r}")
        if list(dataset.parameter_names) != list(names):
            raise FinetuneError(f"the data set's parameters {list(dataset.parameter_names)} are not the OCP's "
                                f"{list(names)}")
        x, p, u = dataset.parameter_arrays(successful_only=True)
    elif isinstance(dataset, (tuple, list)) and len(dataset) in (2, 3):
        x, u = np.asarray(dataset[0], dtype=float), np.asarray(dataset[-1], dtype=float)
        p = np.asarray(dataset[1], dtype=float) if len(dataset) == 3 else np.empty((len(x), 0))
    else:
        raise FinetuneError(f"dataset must be an ampc.data.Dataset or a tuple (states, controls) or (states, "
                            f"params, controls), got a {type(dataset).__name__}")
    nx, nu, npar = ocp.nx, ocp.nu, ocp.n_params
    p = p.reshape(len(p), -1) if p.size or p.ndim == 2 else np.empty((len(x), 0))
    if x.ndim != 2 or x.shape[1] != nx or u.ndim != 2 or u.shape[1] != nu or len(u) != len(x) or \
            p.shape != (len(x), npar):
        raise FinetuneError(f"dataset arrays must be states (n, {nx}), params (n, {npar}) and controls (n, {nu}), "
                            f"got {x.shape}, {p.shape} and {u.shape}")
    keep = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(u), axis=1) & np.all(np.isfinite(p), axis=1)
    if not keep.any():
        raise FinetuneError("the data set has no finite labelled rows")
    return _Labelled(x[keep], p[keep], u[keep])


def _check_policy(policy: Any, ocp: OCP) -> None:
    if not isinstance(policy, Policy):
        raise FinetuneError(f"fine-tuning takes an ampc.policy.Policy, got a {type(policy).__name__}")
    spec = policy.spec
    if tuple(spec.state_names) != tuple(ocp.plant.state_names) or tuple(spec.control_names) != tuple(ocp.plant.control_names):
        raise FinetuneError(f"the policy is for plant {spec.plant!r} (states {list(spec.state_names)}), the OCP for "
                            f"{ocp.plant.name!r} (states {list(ocp.plant.state_names)})")
    if tuple(spec.parameter_names) != tuple(ocp.parameter_names):
        raise FinetuneError(f"the policy takes parameters {list(spec.parameter_names)}, the OCP declares "
                            f"{list(ocp.parameter_names)}: they must be the same, in order")
    if spec.sequence_horizon is not None:
        raise FinetuneError("fine-tuning acts with one control per state: a sequence policy is not supported")


# ---------------------------------------------------------------------- fine-tuning
def finetune(policy: Policy, *, ocp: Any, settings: FinetuneConfig = FinetuneConfig(), rng: np.random.Generator,
             plant: Plant | None = None, dataset: Any = None) -> tuple[Policy, FinetuneLog]:
    """Fine-tune ``policy`` on the closed-loop objective (module docstring); returns a trained copy
    (``policy`` itself is left unchanged) and the log.

    :param policy: an :class:`ampc.policy.Policy` for the OCP's plant and parameters (e.g. a BC or
        DAgger policy); its weights' dtype is kept.
    :param ocp: an :class:`ampc.ocp.OCP`, or a teacher built on one (its ``ocp``: an MPC teacher).
    :param settings: the curriculum, optimiser, weights and start mix.
    :param rng: draws the start states, parameters, batches and the falsifier's samples (the
        caller owns the seed): the same generator state and policy give the same weights.
    :param plant: the model rolled out (default: the OCP's plant).
    :param dataset: labelled data: an :class:`ampc.data.Dataset` or a tuple ``(states, controls)``
        / ``(states, params, controls)``; its states are start states (``dataset_share``) and its
        labels the imitation term's.  ``None``: neither.
    :raises FinetuneError: (one line) for a teacher without an OCP, a plant or cost PyTorch cannot
        express, a policy of another plant or other parameters, or a malformed data set.
    """
    if not isinstance(settings, FinetuneConfig):
        raise FinetuneError(f"settings must be a FinetuneConfig, got a {type(settings).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise FinetuneError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got a "
                            f"{type(rng).__name__}")
    problem = resolve_ocp(ocp)
    _check_policy(policy, problem)
    objective = ClosedLoopObjective(problem, settings, plant)
    labelled = _labelled(dataset, problem)
    started = time.perf_counter()
    model = copy.deepcopy(policy)
    model.train()
    with one_torch_thread():
        history, stages = _train(model, objective, settings, rng, labelled)
    model.eval()
    log = FinetuneLog(history=history, stages=stages, seconds=round(time.perf_counter() - started, 3),
                      settings={k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.__dict__.items()})
    return model, log


def _stage_starts(model: Policy, objective: ClosedLoopObjective, cfg: FinetuneConfig, rng: np.random.Generator,
                  labelled: _Labelled | None) -> tuple[np.ndarray, np.ndarray, dict, dict | None]:
    """The stage's pool of start states and their parameters, and where they came from."""
    ocp, plant = objective.ocp, objective.ocp.plant
    n = cfg.starts
    parts_x, parts_p = [], []
    counts = dict.fromkeys(START_SOURCES, 0)
    summary = None
    n_f = int(round(cfg.falsifier_share * n))
    if n_f > 0:
        model.eval()
        found = FalsifierSettings(region=cfg.falsifier_region, budget=cfg.falsifier_budget,
                                  steps=cfg.falsifier_steps).run(model, objective.plant, rng, ocp.parameters, ocp=ocp)
        model.train()
        summary = found.summary()
        take = min(n_f, found.found)
        if take:
            pick = np.sort(rng.choice(found.found, size=take, replace=False)) if take < found.found else np.arange(take)
            parts_x.append(found.counterexamples[pick])
            parts_p.append(found.params[pick] if found.params is not None else np.empty((take, ocp.n_params)))
            counts["falsifier"] = take
    n_d = int(round(cfg.dataset_share * n)) if labelled is not None else 0
    n_d = min(n_d, n - counts["falsifier"])
    if n_d > 0:
        assert labelled is not None
        pick = rng.choice(len(labelled.states), size=n_d, replace=n_d > len(labelled.states))
        parts_x.append(labelled.states[pick])
        parts_p.append(labelled.params[pick])
        counts["dataset"] = n_d
    n_u = n - counts["falsifier"] - counts["dataset"]
    if n_u > 0:
        centre = plant.state_box.mean(axis=1)
        half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
        parts_x.append(centre + rng.uniform(-1.0, 1.0, size=(n_u, plant.nx)) * half * cfg.uniform_scale)
        parts_p.append(sample_parameters(ocp.parameters, n_u, rng))
        counts["uniform"] = n_u
    return np.concatenate(parts_x), np.concatenate(parts_p).reshape(n, ocp.n_params), counts, summary


def _train(model: Policy, objective: ClosedLoopObjective, cfg: FinetuneConfig, rng: np.random.Generator,
           labelled: _Labelled | None) -> tuple[list, list]:
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    batches = -(-cfg.starts // cfg.batch_size)
    total = batches * sum(cfg.epochs)  # type: ignore[arg-type]
    imitate = labelled is not None and cfg.imitation_weight > 0
    history: list[dict] = []
    stages: list[FinetuneStage] = []
    step_no = 0
    for s, (horizon, epochs) in enumerate(cfg.stages):
        x_pool, p_pool, counts, summary = _stage_starts(model, objective, cfg, rng, labelled)
        stages.append(FinetuneStage(horizon=horizon, epochs=epochs, starts=counts, falsifier=summary))
        for epoch in range(epochs):
            t0 = time.perf_counter()
            order = rng.permutation(cfg.starts)
            sums = dict.fromkeys(("objective", "cost", "box", "envelope", "path", "imitation"), 0.0)
            done = skipped = 0
            for b in range(batches):
                idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
                lr = _rate(cfg, step_no, total)
                for group in optimiser.param_groups:
                    group["lr"] = lr
                step_no += 1
                terms = objective.rollout(model, x_pool[idx], p_pool[idx], horizon)
                loss = terms["objective"].mean()
                imitation = loss.new_zeros(())
                if imitate:
                    assert labelled is not None
                    rows = rng.integers(0, len(labelled.states), size=cfg.imitation_batch)
                    imitation = objective.imitation(model, labelled.states[rows], labelled.params[rows],
                                                    labelled.controls[rows])
                    loss = loss + cfg.imitation_weight * imitation
                if not torch.isfinite(loss):
                    skipped += 1
                    continue
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                optimiser.step()
                done += 1
                sums["objective"] += float(loss.detach())
                sums["imitation"] += float(imitation.detach())
                for key in ("cost", "box", "envelope", "path"):
                    sums[key] += float(terms[key].detach().mean())
            history.append({"stage": s, "horizon": horizon, "epoch": epoch,
                            **{k: (v / done if done else float("nan")) for k, v in sums.items()},
                            "skipped": skipped, "lr": lr, "seconds": round(time.perf_counter() - t0, 4)})
    return history, stages


def _rate(cfg: FinetuneConfig, step: int, total: int) -> float:
    if cfg.lr_schedule == "constant" or total <= 1:
        return cfg.learning_rate
    frac = step / (total - 1)
    return cfg.learning_rate * (COSINE_FLOOR + (1 - COSINE_FLOOR) * 0.5 * (1 + math.cos(math.pi * frac)))


def _run(ctx: RunContext) -> LearnerResult:
    """Fine-tuning as an experiment: the start run's policy and data set, then the run layer
    evaluates and reports the fine-tuned policy like any other."""
    import json
    from pathlib import Path

    from ampc.data import Dataset
    from ampc.files import atomic_write_text
    from ampc.policy import load_policy
    from ampc.policy.sidecar import resolve_policy_dir

    cfg, fc = ctx.config, ctx.config.finetune
    if not fc.start:
        raise FinetuneError("finetune: no policy to start from: run `ampc finetune --policy RUN --out OUT` "
                            "(or set [finetune] start to a run folder)")
    start = Path(fc.start)
    policy = load_policy(resolve_policy_dir(start))
    data_dir = start / "data"
    dataset = Dataset.open(data_dir) if (data_dir / "manifest.json").is_file() else None
    rng = np.random.default_rng([cfg.seed, FINETUNE_STREAM])
    tuned, log = finetune(policy, ocp=ctx.teacher, settings=fc, rng=rng, dataset=dataset)
    atomic_write_text(ctx.run_dir / "finetune.json", json.dumps(log.to_dict(), indent=2))
    return LearnerResult(policy=tuned, dataset=dataset if dataset is not None else ctx.run_dataset(),
                         info={"finetune_seconds": log.seconds, "start": str(start.resolve())})


#: The random stream of a fine-tuning run: ``default_rng([seed, FINETUNE_STREAM])``.
FINETUNE_STREAM = 8

LEARNER = LearnerSpec(name="finetune", command="finetune", run=_run, section="finetune", settings=FinetuneConfig,
                      summary="Fine-tune a finished run's policy on the closed loop of the plant's differentiable "
                              "model (its OCP's costs, box and constraint penalties, imitation of its labels); no "
                              "MPC solve.")


__all__: Sequence[str] = ("COSINE_FLOOR", "ClosedLoopObjective", "FinetuneConfig", "FinetuneError", "FinetuneLog",
                          "FinetuneStage", "START_SOURCES", "closed_loop_objective", "finetune", "resolve_ocp")
