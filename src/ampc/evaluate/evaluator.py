"""One evaluator for every learner: MPC and policy from the same initial states."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence, Union

import numpy as np

from ampc.evaluate.config import EvaluationConfig, evaluation_states
from ampc.evaluate.metrics import (
    bootstrap_rmse_interval, control_rmse, diverged, episode_success, json_ready, rmse_per_control, summary,
    target_half_widths,
)
from ampc.evaluate.holdable import DEFAULT_HORIZON, check_starts
from ampc.evaluate.reference import mpc_reference, reference_key
from ampc.evaluate import parameters as par
from ampc.parallel import Executor, make_executor
from ampc.progress import progress_bar
from ampc.plants import Plant
from ampc.sim import Rollout, rollout, teacher_parameters
from ampc.safety import SafetyConfig, SafetyMonitor, monitored_rollout
from ampc.success import judge_episodes
from ampc.teacher import Labels, Teacher, cached_teacher, lqr_gain, stage_cost
from ampc.teacher.batch import label_states

#: Pass this as ``policy_act`` to evaluate the MPC itself as the policy.
MPC = "mpc"
PolicyAct = Union[Callable[[np.ndarray], np.ndarray], str]


class Evaluation(dict):
    """The ``metrics.json`` dictionary, plus the trajectories behind it.

    :ivar rollouts: ``rollouts[region]["mpc" | "policy" | "policy_with_fallback"]``: the
        :class:`~ampc.sim.Rollout` of every episode of that region (the policy's is the MPC's own
        when the MPC is evaluated; ``policy_with_fallback`` only with a safety monitor).
    :ivar states: the initial states by region.
    :ivar params: the parameters by region (``(n, np)``, or ``(n, T, np)`` with a setpoint
        schedule), or ``None`` without parameters.
    """

    def __init__(self, metrics: dict, rollouts: dict[str, dict[str, Rollout]], states: dict[str, np.ndarray],
                 params: dict[str, np.ndarray] | None = None):
        super().__init__(metrics)
        self.rollouts = rollouts
        self.states = states
        self.params = params

    @property
    def metrics(self) -> dict:
        """The metrics as a plain dict (JSON-ready: non-finite numbers are ``None``)."""
        return dict(self)

    def episode(self, region: str, source: str, index: int = 0) -> np.ndarray:
        """The ``(T + 1, nx)`` trajectory of one episode; ``source`` is a key of ``rollouts[region]``."""
        return self.rollouts[region][source].states[index]


def clipped_lqr_act(teacher: Teacher) -> Callable[[np.ndarray], np.ndarray]:
    """A baseline policy: the teacher's LQR law ``u = clip(-K x)`` at the control bounds."""
    k, lo, hi = lqr_gain(teacher), teacher.plant.u_low, teacher.plant.u_high

    def act(states: np.ndarray) -> np.ndarray:
        return np.clip(-np.atleast_2d(states) @ k.T, lo, hi)

    return act


def _policy_on(policy_act: Callable, plant: Plant, states: np.ndarray, batch: int = 10_000,
               params: np.ndarray | None = None) -> np.ndarray:
    """The policy's controls at ``states`` (with ``params``, one row per state: ``policy_act(x, p)``)."""
    parts = [np.asarray(policy_act(states[i : i + batch]) if params is None
                        else policy_act(states[i : i + batch], params[i : i + batch]), dtype=float).reshape(-1, plant.nu)
             for i in range(0, len(states), batch)]
    u = np.concatenate(parts) if parts else np.empty((0, plant.nu))
    return np.clip(u, plant.u_low, plant.u_high)


def episode_costs(teacher: Teacher, states: np.ndarray, controls: np.ndarray,
                  params: np.ndarray | None = None) -> np.ndarray:
    """Each episode's closed-loop cost ``sum_t l(x_t, u_t, p)`` over its applied steps
    (:func:`ampc.teacher.stage_cost`; the OCP's ``l`` at each episode's parameters where given).

    :returns: ``(n,)``; ``inf`` or NaN where an episode is not finite.
    """
    ocp = getattr(teacher, "ocp", None)
    if params is None or ocp is None:
        return stage_cost(teacher, states, controls)
    n, t = controls.shape[:2]
    x = np.asarray(states, dtype=float)[:, :t, : ocp.nx].reshape(-1, ocp.nx)
    p = par.per_step(params, t)
    with np.errstate(all="ignore"):
        values = np.asarray(ocp.functions["stage_cost"](x.T, controls.reshape(-1, ocp.nu).T, p.T)).reshape(-1)
    return values.reshape(n, t).sum(axis=1)


def episode_penalties(teacher: Teacher, states: np.ndarray, controls: np.ndarray,
                      params: np.ndarray | None = None) -> np.ndarray | None:
    """Each episode's soft-constraint penalty as the OCP prices it, along the closed loop: the
    soft box's ``slack_quadratic * s^2 + slack_linear * s`` on ``x_1..x_T`` (``s`` the distance
    outside B per coordinate, in the state's units) and each soft path constraint's on its
    violation ``max(0, h)`` at the applied steps (as :func:`path_violations`).  Added to
    :func:`episode_costs` it is the OCP's own objective over the episode, so that a controller
    cannot look cheaper than the MPC by leaving a bound the MPC pays to respect.

    :returns: ``(n,)``, or ``None`` where the OCP has no soft box and no soft path constraint (or
        the teacher no OCP).
    """
    ocp = getattr(teacher, "ocp", None)
    if ocp is None or (ocp.state_bounds != "soft" and not any(c.soft for c in ocp.constraints)):
        return None
    x = np.asarray(states, dtype=float)[..., : ocp.nx]
    total = np.zeros(controls.shape[0])
    with np.errstate(all="ignore"):
        if ocp.state_bounds == "soft":
            lo, hi = np.asarray(ocp.plant.state_low, dtype=float), np.asarray(ocp.plant.state_high, dtype=float)
            gap = np.maximum(0.0, np.maximum(x[:, 1:] - hi, lo - x[:, 1:]))
            total += np.sum(ocp.slack_quadratic * gap ** 2 + ocp.slack_linear * gap, axis=(1, 2))
        for c, v in _constraint_violations(ocp, states, controls, params, soft_only=True):
            total += np.sum(c.slack_quadratic * v ** 2 + c.slack_linear * v, axis=(1, 2))
    return total


def _constraint_violations(ocp, states: np.ndarray, controls: np.ndarray, params: np.ndarray | None, *,
                           soft_only: bool = False) -> list:
    """``(constraint, max(0, h))`` of each path constraint at the applied steps, ``(n, T, rows)``:
    zero at t = 0 unless the constraint has ``stages="all"`` (the measured start cannot be helped)."""
    n, t = controls.shape[:2]
    x = np.asarray(states, dtype=float)[:, :t, : ocp.nx].reshape(-1, ocp.nx)
    u = np.asarray(controls, dtype=float).reshape(-1, ocp.nu)
    p = np.repeat(ocp.nominal_parameters[None, :], n, axis=0) if params is None else np.asarray(params, dtype=float)
    p_steps = par.per_step(p, t) if p.shape[-1] else np.zeros((n * t, 0))  # (n, np), or a schedule (n, T, np)
    out = []
    with np.errstate(all="ignore"):
        for c, fn in zip(ocp.constraints, ocp.functions["constraints"]):
            if soft_only and not c.soft:
                continue
            h = np.asarray(fn(x.T, u.T, p_steps.T)).reshape(-1, n * t)
            v = np.maximum(h, 0.0).T.reshape(n, t, -1)  # NaN stays NaN
            if c.stages != "all":
                v[:, 0] = 0.0
            out.append((c, v))
    return out


#: A path constraint ``h(x, u, p) <= 0`` counts as violated at a step where ``h`` exceeds this.
PATH_TOLERANCE = 1e-6


def path_violations(teacher: Teacher, states: np.ndarray, controls: np.ndarray,
                    params: np.ndarray | None = None, *, tolerance: float = PATH_TOLERANCE) -> dict | None:
    """The closed loop against the OCP's path constraints ``h(x, u, p) <= 0``, per episode.

    Each constraint is evaluated at the applied steps ``(x_t, u_t)``, t = 1..T-1 (the measured
    ``x_0`` cannot be helped; t = 0 too for a constraint with ``stages="all"``).

    :returns: ``{"steps": (n,) steps where some row exceeds tolerance, "largest": (n,) the largest
        violation max(0, h)}`` (NaN where not finite), or ``None`` for an OCP without path
        constraints (or a teacher without an OCP).
    """
    ocp = getattr(teacher, "ocp", None)
    if ocp is None or not ocp.constraints:
        return None
    worst = np.zeros(controls.shape[:2])
    for _, v in _constraint_violations(ocp, states, controls, params):
        worst = np.maximum(worst, v.max(axis=2))  # NaN stays NaN
    finite = np.all(np.isfinite(worst), axis=1)
    return {"steps": np.where(finite, np.sum(worst > tolerance, axis=1), -1).astype(np.int64),
            "largest": np.where(finite, worst.max(axis=1, initial=0.0), np.nan)}


def _mpc_region(plant: Plant, ref: Rollout, target: np.ndarray, teacher: Teacher, scale: float,
                params: np.ndarray | None = None, centre: np.ndarray | None = None) -> dict:
    cost = episode_costs(teacher, ref.states, ref.controls, params)
    judged = judge_episodes(plant, ref.states, target, centre=centre)
    return {
        "success_rate": float(np.mean(judged.success)),
        **_failures(judged),
        "episodes": ref.episodes,
        "cost": {**summary(cost), "mean": float(np.mean(cost))},
        "label_failures": float(np.mean(~ref.labels.success)),
        "solve_time_s": summary(ref.labels.solve_time_s),
        "diverged_rate": float(np.mean(diverged(plant, ref.states, scale).any(axis=1))),
    }


def _failures(judged) -> dict:
    """Why the episodes failed (:func:`ampc.success.judge_episodes`): ``failures`` per reason and
    ``left_envelope_step``, the steps at which the ``left_envelope`` ones left 1.05 x B."""
    return {"failures": judged.counts(), "left_envelope_step": judged.left_steps()}


def _closed_loop(plant: Plant, ref: Rollout, pol: Rollout, target: np.ndarray, teacher: Teacher,
                 scale: float, params: np.ndarray | None = None, centre: np.ndarray | None = None) -> dict:
    """Closed-loop metrics of a controller's rollout ``pol`` beside the MPC's ``ref`` (with the
    episodes' ``params``, success around each episode's ``centre``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        cost_ratio = (episode_costs(teacher, pol.states, pol.controls, params)
                      / episode_costs(teacher, ref.states, ref.controls, params))
    both = np.all(np.isfinite(pol.states), axis=(1, 2)) & np.all(np.isfinite(ref.states), axis=(1, 2))
    with np.errstate(over="ignore", invalid="ignore"):
        sq = (pol.states[both] - ref.states[both]) ** 2
        srmse = np.sqrt(sq.mean(axis=(0, 1))) if both.any() else np.full(plant.nx, np.nan)
    judged = judge_episodes(plant, pol.states, target, centre=centre)
    return {
        "success_rate": float(np.mean(judged.success)),
        **_failures(judged),
        "mpc_success_rate": float(np.mean(episode_success(plant, ref.states, target, centre=centre))),
        "state_rmse": dict(zip(plant.state_names, map(float, srmse))),
        "cost_ratio": {**summary(cost_ratio), "non_finite": int(np.sum(~np.isfinite(cost_ratio)))},
        "episodes": pol.episodes,
        "diverged_rate": float(np.mean(diverged(plant, pol.states, scale).any(axis=1))),
    }


def _rmse_sample(use: np.ndarray, size: int | None, rng: np.random.Generator) -> np.ndarray:
    """Indices (sorted) of the visited states that are labelled: every usable one (``size`` None or
    at least their number), else ``size`` of them drawn uniformly without replacement over the
    usable (episode, step) pairs -- never every k-th step, which would weight the first steps,
    where the error concentrates, by k."""
    usable = np.flatnonzero(use)
    if size is None or size >= len(usable):
        return usable
    return np.sort(rng.choice(usable, size=size, replace=False))


def _policy_region(
    plant: Plant, ref: Rollout, pol: Rollout, policy_act: PolicyAct,
    executor: Executor, config: EvaluationConfig, target: np.ndarray, teacher: Teacher,
    params: np.ndarray | None = None, centre: np.ndarray | None = None, policy_parameters: bool = False,
    sample_size: int | None = None, region_index: int = 0, progress: bool = False, region: str = "",
) -> dict:
    is_mpc = isinstance(policy_act, str)
    p_visited = None if params is None else par.per_step(params, pol.steps)
    nu = plant.nu
    names = list(plant.control_names)
    span = plant.u_high - plant.u_low
    # rmse_policy_states: MPC labels at the states the policy visits (diverged ones excluded) --
    # all of them, or a seeded uniform sample of sample_size (EvaluationConfig.rmse_states)
    visited, u_pol = pol.visited(), pol.controls.reshape(-1, nu)
    far = diverged(plant, visited, config.diverged_scale)
    bad_u = ~np.all(np.isfinite(u_pol), axis=1) & ~far
    use = ~far & ~bad_u
    if is_mpc:  # the reference already holds the MPC's label of every state it visits: no sample needed
        pick = np.flatnonzero(use)
        lab_u, lab_ok = ref.labels.controls[pick], ref.labels.success[pick]
    else:
        pick = _rmse_sample(use, sample_size, np.random.default_rng([config.seed, 3, region_index]))
        lab = label_states(teacher, visited[pick], None if p_visited is None else p_visited[pick],
                           executor=executor, chunk_size=config.label_chunk, progress=progress,
                           description=f"MPC labels of the policy's states ({region})")
        lab_u, lab_ok = lab.controls, lab.success
    sampled = len(pick) < int(use.sum())
    lab_ok = lab_ok & np.all(np.isfinite(lab_u), axis=1)
    u_mpc, u_nn = lab_u[lab_ok], u_pol[pick][lab_ok]
    err = np.sqrt(np.mean((u_mpc - u_nn) ** 2, axis=1)) if len(u_nn) else np.empty(0)
    keep = err <= np.quantile(err, 0.99) if len(err) else err.astype(bool)
    # rmse_expert_states: the policy's output at the states the MPC visits (no labels: the MPC's own)
    ref_states, u_ref = ref.visited(), ref.controls.reshape(-1, nu)
    u_at_ref = u_ref if is_mpc else _policy_on(
        policy_act, plant, ref_states, params=p_visited if policy_parameters else None)
    ok_ref = ref.labels.success & np.all(np.isfinite(u_at_ref), axis=1)
    per_pol = rmse_per_control(u_mpc, u_nn)
    per_ref = rmse_per_control(u_ref[ok_ref], u_at_ref[ok_ref])
    interval = (bootstrap_rmse_interval(u_mpc, u_nn, config.rmse_bootstrap,
                                        np.random.default_rng([config.seed, 4, region_index]))
                if sampled else None)
    out = {
        "rmse_policy_states": control_rmse(u_mpc, u_nn),
        "rmse_policy_states_ci95": interval,
        "rmse_policy_states_per_control": dict(zip(names, map(float, per_pol))),
        "rmse_policy_states_relative": dict(zip(names, map(float, per_pol / span))),
        "rmse_expert_states": control_rmse(u_ref[ok_ref], u_at_ref[ok_ref]),
        "rmse_expert_states_per_control": dict(zip(names, map(float, per_ref))),
        "rmse_expert_states_relative": dict(zip(names, map(float, per_ref / span))),
        **_closed_loop(plant, ref, pol, target, teacher, config.diverged_scale, params, centre),
        "states_visited": int(len(visited)),
        "states_excluded_diverged": int(far.sum()),
        "states_non_finite_control": int(bad_u.sum()),
        "states_labelled": int(len(pick)),
        "states_sampled": bool(sampled),
        "mpc_label_failures": int(np.sum(~lab_ok)),
        "rmse_policy_states_without_worst_1pct": control_rmse(u_mpc[keep], u_nn[keep]),
        "control_error": summary(err, (("median", 50), ("p99", 99))),
    }
    if params is not None:  # results per bin of each parameter (ampc.evaluate.parameters.by_parameter)
        final = par.final_parameters(params)
        out["by_parameter"] = par.by_parameter(
            teacher_parameters(teacher), config.parameter_bins, final,
            episode_success(plant, pol.states, target, centre=centre),
            episode_success(plant, ref.states, target, centre=centre),
            p_visited[pick][lab_ok], u_mpc, u_nn)
    return out


#: Results of :func:`_reference_holdable` in this process, by reference and check settings: the
#: check depends only on the MPC reference, which every evaluation of a DAgger run (and reproduce's
#: learner table) shares, so it is solved once per process, not once per evaluated policy.
_HOLDABLE: dict[tuple, tuple[dict, np.ndarray]] = {}


def _reference_holdable(teacher: Teacher, x0: np.ndarray, ref: Rollout, target: np.ndarray,
                        config: EvaluationConfig, simulator: Plant | None, params: np.ndarray | None = None,
                        centre: np.ndarray | None = None, progress: bool = False,
                        region: str = "", executor: Executor | None = None) -> tuple[dict, np.ndarray]:
    """:func:`ampc.evaluate.holdable.check_starts` on the MPC reference ``ref`` from ``x0``: the
    check's dict (without its mask) and the ``(n,)`` holdable mask (with ``params``: each failing
    start checked with its own plant parameters, success around its ``centre``)."""
    plant = teacher.plant
    key = (reference_key(teacher, x0, config.steps, simulator, params), target.tobytes(),
           config.holdable_horizon or DEFAULT_HORIZON, config.holdable_random_guesses, config.seed)
    if key not in _HOLDABLE:
        sim = simulator or plant
        ok = episode_success(sim, ref.states, target, centre=centre)
        with progress_bar(progress and not ok.all(), f"holdable check of the MPC's failed starts ({region})",
                          int(np.sum(~ok))) as advance:
            settings = dict(gain=lqr_gain(teacher), horizon=key[2], random_guesses=config.holdable_random_guesses,
                            seed=config.seed, advance=advance, executor=executor)
            if params is None:
                check = check_starts(sim, ref.states, ref.controls, ok, **settings)
            else:
                names = [p.name for p in teacher_parameters(teacher)]
                in_sim = [i for i, n in enumerate(names) if n in sim.params]
                first = np.asarray(params, dtype=float)
                first = first[:, 0] if first.ndim == 3 else first
                check = par.check_starts_per_parameters(sim, ref.states, ref.controls, ok, first[:, in_sim],
                                                        [names[i] for i in in_sim], **settings)
        _HOLDABLE[key] = (check, np.array(check.pop("holdable"), dtype=bool))
    check, holdable = _HOLDABLE[key]
    return dict(check), holdable.copy()


def _holdable(teacher: Teacher, x0: np.ndarray, runs: dict[str, Rollout], target: np.ndarray,
              config: EvaluationConfig, simulator: Plant | None, mpc_m: dict, pol_m: dict, fb_m: dict | None,
              params: np.ndarray | None = None, centre: np.ndarray | None = None, progress: bool = False,
              region: str = "", executor: Executor | None = None) -> None:
    """Which starts any controller could hold (:mod:`ampc.evaluate.holdable`), and each
    controller's success rate on those: the MPC's failures are told apart as the plant's or its own."""
    check, holdable = _reference_holdable(teacher, x0, runs["mpc"], target, config, simulator, params, centre,
                                          progress, region, executor)
    mpc_m["holdable"] = check
    sim = simulator or teacher.plant

    def record(m: dict, ro: Rollout) -> None:
        ok = episode_success(sim, ro.states, target, centre=centre)
        m["success_rate_holdable"] = float(np.mean(ok[holdable])) if holdable.any() else None
        # the controller's own failures: starts some control sequence holds (indices into the region)
        m["failed_holdable_episodes"] = [int(i) for i in np.flatnonzero(holdable & ~ok)]

    record(mpc_m, runs["mpc"])
    record(pol_m, runs["policy"])
    pol_m["success_upper_bound"] = check["success_upper_bound"]
    if fb_m is not None:
        record(fb_m, runs["policy_with_fallback"])


def success_upper_bound(
    teacher: Teacher, config: EvaluationConfig | None = None, *, region: str = "inside",
    executor: Executor | None = None, cache_dir: str | Path | None = None, simulator: Plant | None = None,
    target_set: Sequence[float] | None = None,
) -> dict:
    """The share of an evaluation's starts (of a region inside B) that some controller could hold.

    The MPC's reference from those starts (from the cache when it was computed before) shows the
    holdable ones; each start it fails is checked with :func:`ampc.evaluate.holdable.check_starts`.
    No controller succeeds on more of these starts than ``success_upper_bound``.

    :returns: the check's dict (``unholdable``, ``checked``, ``excursion``, ``success_upper_bound``,
        settings) with ``mpc_success_rate`` and ``episodes``.
    """
    config = config or EvaluationConfig()
    plant = teacher.plant
    x0 = evaluation_states(plant, config)[region]
    declared = teacher_parameters(teacher)
    p = centre = None
    if declared:  # the evaluation's own p of these starts (ampc.evaluate.parameters)
        p = par.evaluation_parameters(declared, {region: len(x0)}, config, par.target_parameters(teacher.ocp))[region]
        centre = teacher.ocp.target_centre(par.final_parameters(p))
    own = executor is None
    executor = executor or make_executor(config.workers)
    try:
        ref = mpc_reference(teacher, x0, config.steps, executor, cache_dir=cache_dir, simulator=simulator, params=p)
        target = target_half_widths(plant, target_set)
        check, _ = _reference_holdable(teacher, x0, ref, target, config, simulator, p, centre, executor=executor)
    finally:
        if own:
            executor.close()
    ok = episode_success(simulator or plant, ref.states, target, centre=centre)
    return {**check, "mpc_success_rate": float(np.mean(ok)), "episodes": int(len(ok))}


def fallback_labeller(teacher: Teacher, executor: Executor) -> Callable[..., Labels]:
    """MPC labels of a safety monitor's fallback rows (with their parameters, where the teacher's
    OCP declares them), split over the executor's workers."""
    def label(states: np.ndarray, params: np.ndarray | None = None) -> Labels:
        chunk = max(1, -(-len(states) // max(1, executor.workers)))
        return label_states(teacher, states, params, executor=executor, chunk_size=chunk)

    return label


def _latency(fn: Callable[[np.ndarray], object], states: np.ndarray, warmup: int = 3,
             advance: Callable[..., None] | None = None) -> np.ndarray:
    for x in states[:warmup]:
        fn(x)
    times = np.empty(len(states))
    for i, x in enumerate(states):
        start = time.perf_counter()
        fn(x)
        times[i] = time.perf_counter() - start
        if advance is not None:
            advance()
    return times


def _speedups(mpc_s: dict, pol_s: dict) -> dict:
    """The speed-up of the policy over the MPC per step: MPC time over policy time, at the
    median and at the p95 of each."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"speedup_median": mpc_s["median"] / pol_s["median"], "speedup_p95": mpc_s["p95"] / pol_s["p95"]}


def _timing(policy_act: PolicyAct, teacher: Teacher, refs: Sequence[Rollout], config: EvaluationConfig,
            safety: SafetyConfig | None = None, timing_act: PolicyAct | None = None,
            params: Sequence[np.ndarray] | None = None, policy_parameters: bool = False,
            progress: bool = False) -> dict:
    if params is not None:  # time at (x, p): each visited state with its step's parameters
        return _timing_with_parameters(policy_act, teacher, refs, config, timing_act, params, policy_parameters,
                                       progress)
    pool = np.concatenate([r.visited() for r in refs])
    pool = pool[np.all(np.isfinite(pool), axis=1)]
    n = min(config.timing_samples, len(pool))
    if n == 0:
        nan = {"median": float("nan"), "p95": float("nan")}
        return {"mpc": nan, "policy": nan, "speedup_median": float("nan"), "speedup_p95": float("nan"), "samples": 0}
    pick = np.random.default_rng([config.seed, 2]).choice(len(pool), size=n, replace=False)
    states = pool[pick]
    timed = timing_act if timing_act is not None else policy_act
    rounds = 1 + (not isinstance(policy_act, str)) + (safety is not None)
    with progress_bar(progress, "time per step, batch 1 (MPC, policy)", rounds * n) as advance:
        mpc_t = _latency(getattr(teacher, "solve", None) or (lambda x: teacher.label(x[None, :])), states,
                         advance=advance)
        pol_t = mpc_t if isinstance(policy_act, str) else _latency(lambda x: timed(x[None, :]), states,
                                                                   advance=advance)
        mpc_s, pol_s = summary(mpc_t), summary(pol_t)
        out = {"mpc": mpc_s, "policy": pol_s, **_speedups(mpc_s, pol_s), "samples": n}
        if safety is not None:  # the checks' overhead, and MPC solves where they fail (in this process)
            monitor = SafetyMonitor(policy=policy_act, teacher=teacher, config=safety)
            out["policy_with_fallback"] = summary(_latency(lambda x: monitor.act(x[None, :]), states,
                                                           advance=advance))
    return out


def _timing_with_parameters(policy_act: PolicyAct, teacher: Teacher, refs: Sequence[Rollout],
                            config: EvaluationConfig, timing_act: PolicyAct | None, params: Sequence[np.ndarray],
                            policy_parameters: bool, progress: bool = False) -> dict:
    nx = teacher.plant.nx
    pool = np.concatenate([np.hstack([r.visited(), par.per_step(p, r.steps)]) for r, p in zip(refs, params)])
    pool = pool[np.all(np.isfinite(pool), axis=1)]
    n = min(config.timing_samples, len(pool))
    if n == 0:
        nan = {"median": float("nan"), "p95": float("nan")}
        return {"mpc": nan, "policy": nan, "speedup_median": float("nan"), "speedup_p95": float("nan"), "samples": 0}
    rows = pool[np.random.default_rng([config.seed, 2]).choice(len(pool), size=n, replace=False)]
    solve = getattr(teacher, "solve", None)
    timed = timing_act if timing_act is not None else policy_act
    with progress_bar(progress, "time per step, batch 1 (MPC, policy)",
                      n * (1 + (not isinstance(policy_act, str)))) as advance:
        mpc_t = _latency((lambda r: solve(r[:nx], r[nx:])) if solve is not None
                         else (lambda r: teacher.label(r[None, :nx], r[None, nx:])), rows, advance=advance)
        if isinstance(policy_act, str):
            pol_t = mpc_t
        elif policy_parameters:
            pol_t = _latency(lambda r: timed(r[None, :nx], r[None, nx:]), rows, advance=advance)
        else:
            pol_t = _latency(lambda r: timed(r[None, :nx]), rows, advance=advance)
    mpc_s, pol_s = summary(mpc_t), summary(pol_t)
    return {"mpc": mpc_s, "policy": pol_s, **_speedups(mpc_s, pol_s), "samples": n}


def evaluate(
    policy_act: PolicyAct,
    teacher: Teacher,
    config: EvaluationConfig | None = None,
    *,
    executor: Executor | None = None,
    reference_cache: bool = True,
    cache_dir: str | Path | None = None,
    simulator: Plant | None = None,
    target_set: Sequence[float] | None = None,
    states: dict[str, np.ndarray] | None = None,
    safety: SafetyConfig | None = None,
    timing_act: PolicyAct | None = None,
    policy_parameters: bool = False,
    params: dict[str, np.ndarray] | None = None,
    label_budget: int | None = None,
    progress: bool = False,
) -> Evaluation:
    """Evaluate a policy against the MPC from the same initial states.

    :param policy_act: batch controller ``(n, nx) -> (n, nu)`` (stateless; stepped for the whole
        batch at once), or ``"mpc"`` to evaluate the MPC itself (its reference rollouts are the
        policy's, so both RMSEs are exactly 0).
    :param teacher: the MPC (any :class:`ampc.teacher.Teacher`): labels and reference; its plant
        is the simulated one unless ``simulator``.
    :param config: sizes and seed (default :class:`EvaluationConfig`).
    :param executor: runs MPC solves; default one of ``config.workers`` processes, closed after.
    :param reference_cache: reuse MPC reference rollouts from the on-disk cache.
    :param cache_dir: the cache directory (see :mod:`ampc.evaluate.reference`).
    :param simulator: the simulated plant for a model mismatch.
    :param target_set: target half-widths; default the plant's ``target_set``.
    :param states: initial states by region, instead of :func:`evaluation_states`.
    :param safety: also run the policy under a :class:`~ampc.safety.SafetyMonitor` with these
        settings (the MPC solves the flagged states on ``executor``): the closed-loop metrics of
        the monitored policy, its ``fallback_rate`` (fallback steps / steps),
        ``episodes_with_fallback`` and the rate of each check's failures go to
        ``metrics["policy_with_fallback"][region]``, its rollout to
        ``rollouts[region]["policy_with_fallback"]``, its batch-1 latency to
        ``time_per_step_s["policy_with_fallback"]`` and the settings to ``metrics["safety"]``;
        the plain policy's numbers are unchanged.
    :param timing_act: the batch-1 controller whose latency is ``time_per_step_s["policy"]``
        (default ``policy_act``): pass the deployment runtime of the same weights (e.g.
        :func:`ampc.runtime.numpy_runtime`) so that the speed-up is the one a user gets, not the
        PyTorch call overhead.
    :param policy_parameters: the policy takes the teacher's OCP's parameters:
        ``policy_act(states, params)`` with ``params`` ``(n, np)`` in the OCP's order (a parametric
        policy); else it is called with the states alone, also when the OCP declares parameters
        (a state-only policy evaluated across them).
    :param params: each region's parameters (``(n, np)`` or ``(n, T, np)``), instead of
        :func:`ampc.evaluate.parameters.evaluation_parameters`.  Where the teacher's OCP declares
        parameters, every episode has its own (:mod:`ampc.evaluate.parameters`: the region
        ``outside_parameters``, setpoint schedules, success around the moved target,
        ``by_parameter`` in each region's policy metrics and ``evaluation.parameters``); without
        any the evaluation is as before parameters existed.
    :param label_budget: the number of labels the run's own data set holds: with
        ``config.rmse_states = "auto"`` (the default) ``rmse_policy_states`` labels at most this many
        of the policy's visited states in all (a seeded uniform sample, with its bootstrap 95%
        interval), so the evaluation costs no more MPC solves for it than the run's data did;
        ``None`` (unknown) labels every visited state.
    :param progress: a progress bar with the time left on each phase: the MPC reference (where
        it is not cached), the labels of the policy's states, the holdable-start check and the
        timing.
    :returns: an :class:`Evaluation`: the ``metrics.json`` dict with ``.rollouts``.
    """
    from ampc.errors import AmpcError

    if isinstance(policy_act, str) and policy_act != MPC:
        raise AmpcError(f"unknown policy {policy_act!r}: pass a callable or 'mpc'")
    if safety is not None and isinstance(policy_act, str):
        raise AmpcError("the MPC fallback wraps a policy; the MPC itself needs none (drop the fallback)")
    config = config or EvaluationConfig()
    teacher = cached_teacher(teacher)
    plant = teacher.plant
    declared = teacher_parameters(teacher)
    own_states = states is None
    states = states if states is not None else evaluation_states(plant, config)
    if policy_parameters and not declared:
        raise AmpcError("the policy takes parameters but the teacher's OCP declares none: give the OCP's parameters")
    if declared:
        if own_states and config.episodes_outside_parameters:
            states = {**states, par.OUTSIDE_PARAMETERS: par.outside_parameter_states(plant, config)}
        if params is None:
            params = par.evaluation_parameters(declared, {r: len(x) for r, x in states.items()}, config,
                                               par.target_parameters(teacher.ocp))
        missing = sorted(set(states) - set(params))
        if missing:
            raise AmpcError(f"no parameters for region(s) {missing}: give params for every region of states")
    else:
        params = None
    target = target_half_widths(plant, target_set)
    own = executor is None
    executor = executor or make_executor(config.workers)
    mpc_m, pol_m, fb_m, rollouts = {}, {}, {}, {}
    monitor = None
    # with parameters the controller is called (x, p): a state-only policy ignores p
    act_with_parameters = policy_act
    if declared and not policy_parameters and not isinstance(policy_act, str):
        act_with_parameters = lambda x, _p, f=policy_act: f(x)  # noqa: E731
    if safety is not None:
        monitor = SafetyMonitor(policy=act_with_parameters, teacher=teacher, config=safety,
                                label=fallback_labeller(teacher, executor))
    sizes = config.rmse_sample_sizes({r: len(x) for r, x in states.items()}, label_budget)
    try:
        for index, (region, x0) in enumerate(states.items()):
            p = None if params is None else np.asarray(params[region], dtype=float)
            centre = None if p is None else teacher.ocp.target_centre(par.final_parameters(p))
            ref = mpc_reference(teacher, x0, config.steps, executor, cache=reference_cache,
                                cache_dir=cache_dir, simulator=simulator, params=p, progress=progress,
                                description=f"MPC reference ({region})")
            if isinstance(policy_act, str):
                pol = ref
            else:
                with progress_bar(progress, f"policy closed loop ({region}, all episodes at once)", 1) as advance:
                    if p is None:
                        pol = rollout(policy_act, plant, x0, config.steps, simulator=simulator)
                    else:  # the simulated plant takes each episode's p; the policy too where it is parametric
                        pol = rollout(act_with_parameters, plant, x0, config.steps, simulator=simulator, params=p,
                                      parameter_names=[q.name for q in declared])
                    advance()
            rollouts[region] = {"mpc": ref, "policy": pol}
            mpc_m[region] = _mpc_region(plant, ref, target, teacher, config.diverged_scale, p, centre)
            pol_m[region] = _policy_region(plant, ref, pol, policy_act, executor, config, target, teacher,
                                           p, centre, policy_parameters, sizes[region], index, progress, region)
            if monitor is not None:
                with progress_bar(progress, f"policy with the MPC as fallback ({region})", 1) as advance:
                    run = monitored_rollout(monitor, x0, config.steps, simulator=simulator, params=p)
                    advance()
                rollouts[region]["policy_with_fallback"] = run.rollout
                fb_m[region] = {**_closed_loop(plant, ref, run.rollout, target, teacher, config.diverged_scale,
                                               p, centre), **run.summary()}
            if config.holdable_horizon > 0 and len(x0) and np.all(plant.in_box(x0)):
                _holdable(teacher, x0, rollouts[region], target, config, simulator,
                          mpc_m[region], pol_m[region], fb_m.get(region), p, centre, progress, region, executor)
    finally:
        if own:
            executor.close()
    timing = _timing(policy_act, teacher, [r["mpc"] for r in rollouts.values()], config, safety, timing_act,
                     None if params is None else [params[r] for r in rollouts], policy_parameters, progress)
    metrics = {
        "plant": plant.name,
        "evaluation": {
            "episodes": {r: int(len(states.get(r, ()))) for r in ("inside", "outside")},
            "steps": config.steps, "seed": config.seed, "timing_samples": timing.pop("samples"),
            "target_set": target.tolist(), "diverged_scale": config.diverged_scale,
            "rmse_states": config.rmse_states, "label_budget": label_budget,
            "rmse_states_labelled": {r: m.get("states_labelled") for r, m in pol_m.items()},
            "simulator": None if simulator is None else simulator.describe(),
            **({} if params is None else {"parameters": {
                "names": [q.name for q in declared], "units": [q.unit for q in declared],
                "ranges": [[q.low, q.high] for q in declared], "margin": config.parameter_margin,
                "bins": config.parameter_bins, "setpoint_every": config.setpoint_every,
                "setpoints": [declared[i].name for i in par.target_parameters(teacher.ocp)],
                "policy_takes_parameters": bool(policy_parameters) or isinstance(policy_act, str),
                "outside_parameters_episodes": int(len(states.get(par.OUTSIDE_PARAMETERS, ())))}}),
        },
        "mpc": mpc_m,
        "policy": pol_m,
        "time_per_step_s": timing,
        "teacher": teacher.describe(),
        "plant_description": plant.describe(),
    }
    if monitor is not None:
        metrics["policy_with_fallback"] = fb_m
        metrics["safety"] = safety.to_dict()
    return Evaluation(json_ready(metrics), rollouts, states, params)
