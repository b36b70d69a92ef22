"""The failure search: falsification of a policy (after Claviere, Dutta and
Sankaranarayanan 2019: random sampling plus gradient ascent for closed-loop counterexamples, whose
states a learner may have the MPC label).

**The falsifier** (:func:`falsify`) searches initial states from which a policy fails the
success criterion (:func:`ampc.success.episode_success`):

1. sample initial states at random in the region (inside the box, or in the outside shell, as
   :func:`ampc.data.sample_initial_states` does) and simulate each exactly in closed loop
   (:func:`ampc.sim.rollout`); every failure is a counterexample;
2. from the most promising successes (the highest :func:`failure_measure`: near misses), ascend
   the measure by gradient steps on ``x0`` through the policy and the plant in PyTorch
   (:mod:`ampc.plants.differentiable`), projecting back into the region after each step;
   with OCP parameters each near miss keeps the ``p`` it was drawn with (the policy is fed
   ``(x, p)``, the plant parameters among ``p`` are the PyTorch plant's, the target set is centred
   at the OCP's ``r(p)``), or optionally ascends in ``p`` too, projected into the declared ranges;
3. confirm each ascended state with the exact simulation and the success criterion.

For a controller that is not a ``torch.nn.Module`` (the MPC, a NumPy policy) there is no gradient:
only steps 1 and 3 apply, and the whole budget goes to sampling.

It solves no MPC: the counterexample-guided learner (:mod:`ampc.learners.falsify`) and DAgger's
failing starts use it, and so can any tool that asks where a policy fails.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from ampc.data import sample_initial_states, sample_parameters
from ampc.data.sampling import REGIONS
from ampc.errors import AmpcError
from ampc.plants import Plant
from ampc.plants.differentiable import TorchFunction, TorchPlantStep
from ampc.ocp import OCP, Parameter
from ampc.sim import Controller, rollout
from ampc.success import episode_success, target_half_widths

#: The box (relative to B) that an episode must not leave once in B.
EXIT_SCALE = 1.05
#: Measure given to a trajectory that is not finite (it fails whatever the rest says).
NON_FINITE_MEASURE = 1e3
_FLOOR = -1e3


# ---------------------------------------------------------------------- the failure measure
def _smooth_max(values: torch.Tensor, temperature: float, dim: int | tuple[int, ...]) -> torch.Tensor:
    """``temperature * logsumexp(values / temperature)`` over ``dim``; the hard max at 0."""
    if temperature <= 0:
        return torch.amax(values, dim=dim)
    return temperature * torch.logsumexp(values / temperature, dim=dim)


def failure_measure(plant: Plant, states: torch.Tensor | np.ndarray, *, target_set: Sequence[float] | None = None,
                    temperature: float = 0.0, centre: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
    """How far a closed-loop trajectory is from failing the success criterion (> 0: it fails).

    With ``z_t = (x_t - centre) / half_width`` (the state in box units, so ``max_i |z_t,i| <= 1`` is
    "in B") and ``w`` the target set's half-widths, three log-ratios measure the three ways to fail:

    * target: ``max_i log(|x_T,i - c_i| / w_i)`` -- positive when the final state is outside the
      target set around its centre ``c`` (a setpoint moves it: ``centre``);
    * exit: ``max_{t >= t_in} max_i log(|z_t,i| / 1.05)`` -- positive when, after its first step
      ``t_in`` in B, the state leaves 1.05 x B (for an inside start ``t_in = 0``);
    * entry: ``min_t max_i log |z_t,i|`` -- positive when the state never enters B.

    The measure is the largest of them; it is positive exactly when the episode fails the
    criterion (a non-finite trajectory gets :data:`NON_FINITE_MEASURE`).  Log-ratios make the terms
    comparable (a factor 2 outside the target set weighs as a factor 2 outside the box).  With
    ``temperature`` > 0 every max (and the min) is the smooth ``temperature * logsumexp(./temperature)``
    instead, whose gradient reaches every step and coordinate near the maximum; the target and
    exit terms and their combination then exceed the hard value by at most
    ``temperature * log(2 (T + 1) nx)``, and the entry term lies below it by at most
    ``temperature * log((T + 1) nx)``.  ``t_in`` is found on the trajectory and held fixed (it is
    piecewise constant in ``x0``).  Gradients flow to ``states`` when it is a tensor that has them.

    :param plant: gives the box B.
    :param states: ``(n, T + 1, nx)`` trajectories.
    :param target_set: target half-widths (default: the plant's, as the evaluator uses).
    :param temperature: smoothing of the max and min (0: exact max and min).
    :param centre: the target set's centre, ``(nx,)`` or one row per trajectory ``(n, nx)`` (with
        parameters: :meth:`ampc.ocp.OCP.target_centre` of each episode's ``p``), as
        :func:`ampc.evaluate.episode_success` takes it; default the plant's ``target_centre``, else
        the origin.  Gradients flow to it when it is a tensor that has them.
    :returns: ``(n,)`` measures.
    """
    x = torch.as_tensor(states)
    if not x.is_floating_point():
        x = x.double()
    dtype, device = x.dtype, x.device
    if centre is None:  # the target set's centre (the name is the box's centre below)
        centre = np.zeros(plant.nx) if plant.target_centre is None else np.asarray(plant.target_centre, dtype=float)
    c = torch.as_tensor(centre).to(dtype=dtype, device=device)
    centre = torch.as_tensor(plant.state_box.mean(axis=1), dtype=dtype, device=device)
    half = torch.as_tensor((plant.state_box[:, 1] - plant.state_box[:, 0]) / 2, dtype=dtype, device=device)
    w = torch.as_tensor(target_half_widths(plant, target_set), dtype=dtype, device=device)
    finite = torch.isfinite(x).all(dim=-1).all(dim=-1)
    x = torch.where(torch.isfinite(x), x, torch.zeros_like(x))
    tiny = 1e-12
    log_z = torch.log(torch.clamp(torch.abs((x - centre) / half), min=tiny))  # (n, T+1, nx)
    target = _smooth_max(torch.log(torch.clamp(torch.abs(x[:, -1] - c) / w, min=tiny)), temperature, dim=-1)
    box_norm = _smooth_max(log_z, temperature, dim=-1)  # (n, T+1): log of the box norm of x_t
    with torch.no_grad():
        inside = torch.amax(log_z, dim=-1) <= 0
        after = torch.cummax(inside.to(torch.int8), dim=1).values.bool()
    # steps before the first entry are left out of the exit term (a finite floor keeps the
    # smooth max's gradient finite when the state never enters B)
    floor = torch.full_like(log_z, _FLOOR)
    exit_ = _smooth_max(torch.where(after[..., None], log_z - np.log(EXIT_SCALE), floor), temperature, dim=(1, 2))
    entry = -_smooth_max(-box_norm, temperature, dim=1)
    terms = torch.stack([target, torch.where(after.any(dim=1), exit_, entry)], dim=1)
    measure = _smooth_max(terms, temperature, dim=1)
    return torch.where(finite, measure, torch.full_like(measure, NON_FINITE_MEASURE))


# ---------------------------------------------------------------------- rollouts
def torch_rollout(policy: torch.nn.Module, step: TorchPlantStep, x0: torch.Tensor, steps: int,
                  params: torch.Tensor | None = None) -> torch.Tensor:
    """Closed loop of a torch policy and the torch plant: ``(n, nx)`` -> ``(n, steps + 1, nx)``.

    The plant runs in the dtype of ``x0`` (float64 reproduces :meth:`Plant.step`), the policy in the
    dtype of its weights; controls are saturated at the plant's bounds, as :func:`ampc.sim.rollout`
    applies them.  Gradients flow from the trajectory to ``x0`` through both.

    With ``params`` (``(n, np)``, each episode's parameters, constant in it, as
    :func:`ampc.sim.rollout` takes them) the policy is called ``policy(x, p)`` (a parametric
    :class:`~ampc.policy.Policy`) and the plant ``step(x, u, p)`` (a :class:`TorchPlantStep` made
    with the parameters' names: the plant parameters among them are each row's); gradients reach
    ``params`` as well when it has them.
    """
    plant = step.plant
    param = next(policy.parameters(), None)
    pdtype, pdevice = (param.dtype, param.device) if param is not None else (x0.dtype, x0.device)
    lo = torch.as_tensor(plant.u_low, dtype=x0.dtype, device=x0.device)
    hi = torch.as_tensor(plant.u_high, dtype=x0.dtype, device=x0.device)
    xs, x = [x0], x0
    p = p_policy = None
    if params is not None:
        p = torch.as_tensor(params).to(device=x0.device, dtype=x0.dtype).reshape(len(x0), -1)
        p_policy = p.to(device=pdevice, dtype=pdtype)
    for _ in range(steps):
        xp = x.to(device=pdevice, dtype=pdtype)
        u = policy(xp) if p_policy is None else policy(xp, p_policy)
        u = u.to(device=x0.device, dtype=x0.dtype).reshape(-1, plant.nu)
        x = step(x, torch.clamp(u, lo, hi)) if p is None else step(x, torch.clamp(u, lo, hi), p)
        xs.append(x)
    return torch.stack(xs, dim=1)


def _exact_act(policy: Callable | torch.nn.Module, parametric: bool = False) -> Controller:
    """The controller that the exact simulation runs: ``policy.act`` or a no-grad forward
    (``forward(x, p)`` when ``parametric``)."""
    if hasattr(policy, "act") and callable(policy.act):
        return policy.act
    if isinstance(policy, torch.nn.Module):
        param = next(policy.parameters(), None)
        dtype = param.dtype if param is not None else torch.float64

        def act(states: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return policy(torch.as_tensor(states, dtype=dtype)).double().numpy()

        def act_p(states: np.ndarray, params: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                u = policy(torch.as_tensor(states, dtype=dtype), torch.as_tensor(params, dtype=dtype))
                return np.asarray(u.double().numpy())

        return act_p if parametric else act  # type: ignore[return-value]
    if callable(policy):
        return policy
    raise AmpcError(f"cannot falsify a {type(policy).__name__}: pass a torch policy or a callable states -> controls")


# ---------------------------------------------------------------------- region projection
def project(plant: Plant, states: np.ndarray, region: str, *, outer_scale: float = 1.5) -> np.ndarray:
    """The nearest states of ``region``: into B (``inside``) or into the shell 1.5 x B minus B.

    For ``outside``, a state is clipped to ``outer_scale`` x B; if it is then in B, the coordinate
    closest to B's boundary (in box units) is moved just past it.  Previous controls (the
    ``<control>_prev`` states of an input-rate plant) are clipped to their bounds, as
    :func:`ampc.data.sample_initial_states` draws them: only the physical states leave B.
    """
    centre = plant.state_box.mean(axis=1)
    half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    z = (np.asarray(states, dtype=float) - centre) / half
    base = plant.base_nx
    if region == "inside":
        z = np.clip(z, -1.0, 1.0)
    else:
        z[:, :base] = np.clip(z[:, :base], -outer_scale, outer_scale)
        z[:, base:] = np.clip(z[:, base:], -1.0, 1.0)
        inside = np.all(np.abs(z) <= 1.0, axis=1)
        if inside.any():
            zi = z[inside]
            j = np.argmax(np.abs(zi[:, :base]), axis=1)
            rows = np.arange(len(zi))
            sign = np.where(zi[rows, j] >= 0, 1.0, -1.0)
            zi[rows, j] = sign * (1.0 + 1e-6)
            z[inside] = zi
    return centre + z * half


# ---------------------------------------------------------------------- the falsifier
@dataclass(frozen=True)
class Falsification:
    """What :func:`falsify` found.

    :ivar counterexamples: ``(m, nx)`` initial states from which the policy fails (confirmed by
        the exact simulation and the success criterion), most severe first.
    :ivar trajectories: ``(m, steps + 1, nx)`` their exact closed-loop trajectories.
    :ivar measures: ``(m,)`` their failure measures (:func:`failure_measure`, hard max).
    :ivar found_by: ``(m,)`` ``"sampling"`` or ``"gradient"``: which phase found each.
    :ivar candidates_tried: initial states judged by the exact simulation.
    :ivar budget: the budget given, in closed-loop rollouts (see :func:`falsify`).
    :ivar budget_used: rollouts spent (at most ``budget``).
    :ivar gradient_steps: gradient steps taken (0 for a controller without gradients).
    :ivar region: ``inside`` or ``outside``.
    :ivar steps: episode length.
    :ivar params: ``(m, np)`` each counterexample's parameters (constant in its episode), or
        ``None`` without parameters.
    """

    counterexamples: np.ndarray
    trajectories: np.ndarray
    measures: np.ndarray
    found_by: np.ndarray
    candidates_tried: int
    budget: int
    budget_used: int
    gradient_steps: int
    region: str
    steps: int
    params: np.ndarray | None = None

    @property
    def found(self) -> int:
        """Number of counterexamples."""
        return len(self.counterexamples)

    def summary(self) -> dict:
        """JSON-ready counts (for ``state.json`` and reports)."""
        return {"counterexamples": self.found, "by_sampling": int(np.sum(self.found_by == "sampling")),
                "by_gradient": int(np.sum(self.found_by == "gradient")), "candidates_tried": self.candidates_tried,
                "budget": self.budget, "budget_used": self.budget_used, "gradient_steps": self.gradient_steps,
                "region": self.region, "steps": self.steps}


class _Centres:
    """The target set's centre of each episode from its parameters: ``target(p)`` of ``ocp``
    (:meth:`ampc.ocp.OCP.target_centre`, and its CasADi function in PyTorch for the gradient),
    padded with zeros for states the OCP's plant lacks (a label plant's previous control);
    ``None`` where the OCP has no target (the plant's centre then stands)."""

    def __init__(self, ocp: OCP | None, plant: Plant) -> None:
        fn = None if ocp is None else ocp.functions.get("target")
        self.ocp = ocp if fn is not None else None
        self.torch_target = TorchFunction(fn) if fn is not None else None
        self.pad = plant.nx - (ocp.nx if ocp is not None else plant.nx)

    def numpy(self, params: np.ndarray | None) -> np.ndarray | None:
        if self.ocp is None or params is None:
            return None
        c = self.ocp.target_centre(params)
        return np.concatenate([c, np.zeros((len(c), self.pad))], axis=1) if self.pad else c

    def torch(self, params: torch.Tensor | None) -> torch.Tensor | None:
        if self.torch_target is None or params is None:
            return None
        out = self.torch_target(params)
        c = out[0] if isinstance(out, tuple) else out
        return torch.cat([c, c.new_zeros((len(c), self.pad))], dim=1) if self.pad else c


def _judge(act: Controller, plant: Plant, x0: np.ndarray, steps: int, target: np.ndarray,
           batch: int, params: np.ndarray | None = None, names: Sequence[str] = (),
           centres: _Centres | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closed loop of ``x0`` (with each episode's ``params``): trajectories, success (the
    criterion, around each episode's target centre) and hard failure measure."""
    trajs, ok = [], []
    centre = None if centres is None else centres.numpy(params)
    for a in range(0, len(x0), batch):
        run = rollout(act, plant, x0[a : a + batch], steps, params=None if params is None else params[a : a + batch],
                      parameter_names=names)
        trajs.append(run.states)
        ok.append(episode_success(plant, run.states, target, centre=None if centre is None else centre[a : a + batch]))
    states = np.concatenate(trajs) if trajs else np.empty((0, steps + 1, plant.nx))
    success = np.concatenate(ok) if ok else np.empty(0, dtype=bool)
    measure = failure_measure(plant, states, target_set=target, centre=centre).numpy() if len(states) else np.empty(0)
    return states, success, measure


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """PyTorch on one thread: the falsifier's batches are small, and on a busy machine extra
    threads spin-wait (a batch-8 512 x 512 layer measured ~50x slower with 2 threads than with 1)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass(frozen=True)
class FalsifierSettings:
    """How each round of :func:`counterexample_guided` falsifies its policy (see :func:`falsify`).

    :param region: where initial states are searched (``inside`` or ``outside``).
    :param budget: closed-loop rollouts per round.
    :param steps: episode length of the search (and of the labelled trajectories).
    :param sample_fraction: share of the budget spent on random samples.
    :param top_k: near misses moved by gradient ascent.
    :param step_size: gradient step in box units.
    :param temperature: smoothing of the ascended measure.
    :param margin: measure at which an ascended state stops.
    :param ascend_parameters: with OCP parameters, let the gradient steps move each near miss's
        ``p`` too, within the declared ranges (default: ``p`` held at its draw; see :func:`falsify`).
    """

    region: str = "inside"
    budget: int = 2048
    steps: int = 250
    sample_fraction: float = 0.5
    top_k: int = 32
    step_size: float = 0.05
    temperature: float = 0.01
    margin: float = 0.05
    ascend_parameters: bool = False

    def run(self, policy: torch.nn.Module | Controller, plant: Plant, rng: np.random.Generator,
            parameters: Sequence[Parameter] = (), *, ocp: OCP | None = None) -> Falsification:
        """:func:`falsify` with these settings (``ocp``: the OCP declaring ``parameters``, whose
        ``target(p)`` centres each episode's target set)."""
        return falsify(policy, plant, region=self.region, budget=self.budget, steps=self.steps, rng=rng,
                       sample_fraction=self.sample_fraction, top_k=self.top_k, step_size=self.step_size,
                       temperature=self.temperature, margin=self.margin, parameters=parameters, ocp=ocp,
                       ascend_parameters=self.ascend_parameters)


_D = FalsifierSettings()  # the search's defaults, once


def falsify(
    policy: torch.nn.Module | Controller, plant: Plant, *, region: str = _D.region, budget: int = _D.budget,
    steps: int = _D.steps, rng: np.random.Generator, sample_fraction: float = _D.sample_fraction,
    top_k: int = _D.top_k, step_size: float = _D.step_size, temperature: float = _D.temperature,
    margin: float = _D.margin,
    target_set: Sequence[float] | None = None, outer_scale: float = 1.5, batch: int = 4096,
    parameters: Sequence[Parameter] = (), ocp: OCP | None = None, ascend_parameters: bool = _D.ascend_parameters,
) -> Falsification:
    """Search initial states of ``region`` from which ``policy`` fails in closed loop.

    The budget counts closed-loop rollouts of ``steps`` steps, one per initial state simulated:
    a random sample costs 1 (its exact simulation), a gradient step costs 1 per state it moves
    (a PyTorch rollout, forward and backward), a confirmation costs 1.

    1. Sampling: ``round(sample_fraction * budget)`` states (all of the budget for a controller
       that is not a ``torch.nn.Module``) drawn uniformly in the region, simulated exactly and
       judged by :func:`ampc.evaluate.episode_success`; the failures are counterexamples.
    2. Gradient ascent (torch policies only): the ``top_k`` successful samples of highest
       :func:`failure_measure` (near misses) take steps on ``x0`` in box units,
       ``z <- z + step_size * g / max|g|`` with ``g`` the gradient of the smooth measure
       (``temperature``) through :func:`torch_rollout`, each followed by :func:`project` into the
       region.  A state stops moving once its exact measure exceeds ``margin``; each keeps the
       point of highest measure it reached.  The steps use the budget left after reserving one
       confirmation per state.  With ``parameters`` each keeps its ``p`` (or, with
       ``ascend_parameters``, moves it as well).
    3. Confirmation: each moved state is simulated exactly and judged as in 1.

    :param policy: a ``torch.nn.Module`` mapping ``(n, nx)`` tensors to ``(n, nu)`` controls (with
        ``parameters``: ``forward(x, p)``, as a parametric :class:`~ampc.policy.Policy`; its ``act``
        is what the exact simulation runs), or any batch controller ``states -> controls`` of
        :mod:`ampc.sim` (e.g. ``MPCTeacher.label``).
    :param plant: the plant (the exact simulation and, translated, the PyTorch one).
    :param region: ``inside`` (the box B) or ``outside`` (``outer_scale`` x B minus B).
    :param budget: closed-loop rollouts to spend (see above).
    :param steps: episode length T.
    :param rng: draws the random samples (the caller owns the seed).
    :param sample_fraction: share of the budget spent on random samples (torch policies).
    :param top_k: states moved by gradient ascent.
    :param step_size: gradient step, as a fraction of the box half-width, of the coordinate that
        moves most.
    :param temperature: smoothing of the ascended measure (see :func:`failure_measure`).
    :param margin: measure beyond which an ascended state stops moving (a predicted failure).
    :param target_set: target half-widths (default: the plant's).
    :param outer_scale: size of the outer box of ``outside``, relative to B.
    :param batch: states simulated exactly at once.
    :param parameters: the OCP's parameters: each candidate draws its own (uniform in the ranges,
        from ``rng`` after its initial state), constant in its episode, and the policy is called
        ``act(states, params)`` (a torch policy ``forward(x, p)``); the plant parameters among them
        are the simulated plant's, in the exact and the PyTorch rollout alike.  Each near miss is
        ascended from the ``p`` it was drawn with, held fixed unless ``ascend_parameters``.
    :param ocp: the OCP that declares ``parameters`` (its names, in order): with a ``target``
        ``r(p)`` the target set of each episode is centred at its ``r(p)``, in the success verdict
        and in the failure measure (default: the plant's target centre for every episode).
    :param ascend_parameters: let the gradient steps move ``p`` too, in units of each parameter's
        half-range with the states' step rule (the largest of all coordinates moves
        ``step_size``), projected back into the declared ranges; the gradient reaches ``p``
        through the policy's input, the plant parameters and ``r(p)``.  Off by default: held fixed,
        the counterexamples keep the uniform draw of ``p`` of the sampling step, so the data a
        round labels covers the range as the evaluation does, rather than piling up at the range
        ends where an ascent in ``p`` tends to stop.
    :raises AmpcError: on an unknown region or a budget below 1, or an ``ocp`` whose parameters
        are not ``parameters``.
    """
    if region not in REGIONS:
        raise AmpcError(f"unknown region {region!r}: use inside or outside")
    if budget < 1 or steps < 1:
        raise AmpcError(f"the falsifier needs a budget and steps of at least 1, got budget={budget}, steps={steps}")
    if not 0 < sample_fraction <= 1:
        raise AmpcError(f"sample_fraction must be in (0, 1], got {sample_fraction}")
    names = tuple(p.name for p in parameters)
    if ocp is not None and ocp.parameter_names != names:
        raise AmpcError(f"the falsifier's parameters {list(names)} are not the OCP's {list(ocp.parameter_names)}: "
                        "pass the OCP's own parameters (ocp.parameters)")
    with one_torch_thread():
        return _falsify(policy, plant, region=region, budget=budget, steps=steps, rng=rng,
                        sample_fraction=sample_fraction, top_k=top_k, step_size=step_size, temperature=temperature,
                        margin=margin, target=target_half_widths(plant, target_set), outer_scale=outer_scale,
                        batch=batch, parameters=tuple(parameters), centres=_Centres(ocp, plant),
                        ascend_parameters=ascend_parameters)


def _falsify(policy, plant, *, region, budget, steps, rng, sample_fraction, top_k, step_size, temperature, margin,
             target, outer_scale, batch, parameters=(), centres=None, ascend_parameters=False) -> Falsification:
    act = _exact_act(policy, parametric=bool(parameters))
    names = tuple(p.name for p in parameters)
    differentiable = isinstance(policy, torch.nn.Module)
    # 1. random samples, simulated exactly
    n_samples = max(1, int(round(sample_fraction * budget))) if differentiable else budget
    x_s = sample_initial_states(plant, n_samples, region, rng, outer_scale=outer_scale)
    p_s = sample_parameters(parameters, n_samples, rng) if parameters else None
    traj_s, ok_s, m_s = _judge(act, plant, x_s, steps, target, batch, p_s, names, centres)
    used = n_samples
    found = [(x_s[~ok_s], traj_s[~ok_s], m_s[~ok_s], "sampling", None if p_s is None else p_s[~ok_s])]
    tried = n_samples
    n_steps = 0
    # 2. gradient ascent from the near misses
    left = budget - used
    near = np.flatnonzero(ok_s)
    k = min(top_k, len(near), left // 2)
    if differentiable and k > 0:
        pick = near[np.argsort(-m_s[near], kind="stable")[:k]]
        start, start_p = x_s[pick], None if p_s is None else p_s[pick]
        best_x, best_p, best_m, n_steps, spent = _ascend(
            policy, plant, start, region, steps, target, budget=left - k, step_size=step_size,
            temperature=temperature, margin=margin, outer_scale=outer_scale, start_params=start_p,
            parameters=parameters, centres=centres, ascend_parameters=ascend_parameters)
        used += spent
        # 3. confirm the states (and parameters) that moved
        moved = np.any(best_x != start, axis=1)
        if best_p is not None:
            moved |= np.any(best_p != start_p, axis=1)
        if moved.any():
            p_m = None if best_p is None else best_p[moved]
            traj_g, ok_g, m_g = _judge(act, plant, best_x[moved], steps, target, batch, p_m, names, centres)
            used += int(moved.sum())
            tried += int(moved.sum())
            found.append((best_x[moved][~ok_g], traj_g[~ok_g], m_g[~ok_g], "gradient",
                          None if p_m is None else p_m[~ok_g]))
    x = np.concatenate([f[0] for f in found])
    traj = np.concatenate([f[1] for f in found])
    meas = np.concatenate([f[2] for f in found])
    by = np.concatenate([np.full(len(f[0]), f[3]) for f in found]).astype(str)
    order = np.argsort(-meas, kind="stable")
    params = None if p_s is None else np.concatenate([f[4] for f in found])[order]
    return Falsification(counterexamples=x[order], trajectories=traj[order], measures=meas[order],
                         found_by=by[order], candidates_tried=tried, budget=budget, budget_used=used,
                         gradient_steps=n_steps, region=region, steps=steps, params=params)


def _ascend(policy: torch.nn.Module, plant: Plant, start: np.ndarray, region: str, steps: int, target: np.ndarray,
            *, budget: int, step_size: float, temperature: float, margin: float, outer_scale: float,
            start_params: np.ndarray | None = None, parameters: Sequence[Parameter] = (),
            centres: _Centres | None = None, ascend_parameters: bool = False):
    """Gradient ascent of the failure measure on ``start`` (each row with its ``start_params``,
    held fixed unless ``ascend_parameters``); returns (best x0, best p, best measure, steps, spent)."""
    sim = TorchPlantStep(plant, parameter_names=[p.name for p in parameters])
    half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    x = start.copy()
    p = None if start_params is None else np.array(start_params, dtype=float)
    move_p = ascend_parameters and p is not None
    if p is not None:
        p_low = np.array([q.low for q in parameters], dtype=float)
        p_high = np.array([q.high for q in parameters], dtype=float)
        p_half = (p_high - p_low) / 2
        p_unit = np.where(p_half > 0, p_half, 1.0)  # a parameter of one value does not move
    best_x, best_m = start.copy(), np.full(len(start), -np.inf)
    best_p = None if p is None else p.copy()
    active = np.ones(len(start), dtype=bool)
    spent = n_steps = 0
    while active.any() and spent + int(active.sum()) <= budget:
        idx = np.flatnonzero(active)
        x0 = torch.tensor(x[idx], dtype=torch.float64, requires_grad=True)
        p0 = None if p is None else torch.tensor(p[idx], dtype=torch.float64, requires_grad=move_p)
        traj = torch_rollout(policy, sim, x0, steps, p0)
        centre = None if centres is None else centres.torch(p0)
        soft = failure_measure(plant, traj, target_set=target, temperature=temperature, centre=centre)
        wrt = [x0] if p0 is None or not move_p else [x0, p0]
        grads = torch.autograd.grad(soft.sum(), wrt, allow_unused=True)
        hard = failure_measure(plant, traj.detach(), target_set=target,
                               centre=None if centre is None else centre.detach()).numpy()
        spent += len(idx)
        n_steps += 1
        better = hard > best_m[idx]
        best_m[idx[better]] = hard[better]
        best_x[idx[better]] = x[idx[better]]
        if p is not None and best_p is not None:
            best_p[idx[better]] = p[idx[better]]
        active[idx[hard > margin]] = False  # predicted failure: stop moving, confirm it
        parts = [_unit_gradient(grads[0], x0, half)]  # d measure / d z
        if len(wrt) > 1:
            parts.append(_unit_gradient(grads[1], wrt[1], p_unit) * (p_half > 0))
        g = np.concatenate(parts, axis=1)
        scale = np.max(np.abs(g), axis=1, keepdims=True)
        move = active[idx] & (scale[:, 0] > 0)
        z_step = np.where(move[:, None], step_size * g / np.where(scale > 0, scale, 1.0), 0.0)
        moved_to = project(plant, x[idx] + z_step[:, : plant.nx] * half, region, outer_scale=outer_scale)
        change = np.max(np.abs(moved_to - x[idx]) / half, axis=1)
        x[idx] = moved_to
        if move_p and p is not None:
            p_to = np.clip(p[idx] + z_step[:, plant.nx :] * p_unit, p_low, p_high)  # into the declared ranges
            change = np.maximum(change, np.max(np.abs(p_to - p[idx]) / p_unit, axis=1))
            p[idx] = p_to
        active[idx[change < 1e-9]] = False  # no gradient, or held at the region's edge
    return best_x, best_p, best_m, n_steps, spent


def _unit_gradient(grad: torch.Tensor | None, like: torch.Tensor, unit: np.ndarray) -> np.ndarray:
    """A gradient in the coordinates' units (``d / dz`` with ``v = centre + z * unit``), its
    non-finite entries (and an unused input's) zero."""
    if grad is None:
        return np.zeros(tuple(like.shape))
    g = torch.nan_to_num(grad * torch.as_tensor(unit, dtype=grad.dtype), nan=0.0, posinf=0.0, neginf=0.0)
    return np.asarray(g.numpy())
