"""One evaluator for every learner: MPC and policy from the same initial states (SPEC section 5)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence, Union

import numpy as np

from ampc.evaluate.config import EvaluationConfig, evaluation_states
from ampc.evaluate.metrics import control_rmse, diverged, episode_success, json_ready, summary, target_half_widths
from ampc.evaluate.holdable import DEFAULT_HORIZON, check_starts
from ampc.evaluate.reference import mpc_reference, reference_key
from ampc.parallel import Executor, make_executor
from ampc.plants import Plant
from ampc.sim import Rollout, rollout
from ampc.safety import SafetyConfig, SafetyMonitor, monitored_rollout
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
    """

    def __init__(self, metrics: dict, rollouts: dict[str, dict[str, Rollout]], states: dict[str, np.ndarray]):
        super().__init__(metrics)
        self.rollouts = rollouts
        self.states = states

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


def _policy_on(policy_act: Callable, plant: Plant, states: np.ndarray, batch: int = 10_000) -> np.ndarray:
    parts = [np.asarray(policy_act(states[i : i + batch]), dtype=float).reshape(-1, plant.nu)
             for i in range(0, len(states), batch)]
    u = np.concatenate(parts) if parts else np.empty((0, plant.nu))
    return np.clip(u, plant.u_low, plant.u_high)


def _mpc_region(plant: Plant, ref: Rollout, target: np.ndarray, teacher: Teacher, scale: float) -> dict:
    cost = stage_cost(teacher, ref.states, ref.controls)
    return {
        "success_rate": float(np.mean(episode_success(plant, ref.states, target))),
        "episodes": ref.episodes,
        "cost": {**summary(cost), "mean": float(np.mean(cost))},
        "label_failures": float(np.mean(~ref.labels.success)),
        "solve_time_s": summary(ref.labels.solve_time_s),
        "diverged_rate": float(np.mean(diverged(plant, ref.states, scale).any(axis=1))),
    }


def _closed_loop(plant: Plant, ref: Rollout, pol: Rollout, target: np.ndarray, teacher: Teacher,
                 scale: float) -> dict:
    """Closed-loop metrics of a controller's rollout ``pol`` beside the MPC's ``ref``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        cost_ratio = (stage_cost(teacher, pol.states, pol.controls)
                      / stage_cost(teacher, ref.states, ref.controls))
    both = np.all(np.isfinite(pol.states), axis=(1, 2)) & np.all(np.isfinite(ref.states), axis=(1, 2))
    with np.errstate(over="ignore", invalid="ignore"):
        sq = (pol.states[both] - ref.states[both]) ** 2
        srmse = np.sqrt(sq.mean(axis=(0, 1))) if both.any() else np.full(plant.nx, np.nan)
    return {
        "success_rate": float(np.mean(episode_success(plant, pol.states, target))),
        "mpc_success_rate": float(np.mean(episode_success(plant, ref.states, target))),
        "state_rmse": dict(zip(plant.state_names, map(float, srmse))),
        "cost_ratio": {**summary(cost_ratio), "non_finite": int(np.sum(~np.isfinite(cost_ratio)))},
        "episodes": pol.episodes,
        "diverged_rate": float(np.mean(diverged(plant, pol.states, scale).any(axis=1))),
    }


def _policy_region(
    plant: Plant, ref: Rollout, pol: Rollout, policy_act: PolicyAct,
    executor: Executor, config: EvaluationConfig, target: np.ndarray, teacher: Teacher,
) -> dict:
    is_mpc = isinstance(policy_act, str)
    nu = plant.nu
    # rmse_policy_states: MPC labels at every state the policy visits (diverged ones excluded).
    visited, u_pol = pol.visited(), pol.controls.reshape(-1, nu)
    far = diverged(plant, visited, config.diverged_scale)
    bad_u = ~np.all(np.isfinite(u_pol), axis=1) & ~far
    use = ~far & ~bad_u
    if is_mpc:  # the reference already holds the MPC's label of every state it visits
        lab_u, lab_ok = ref.labels.controls[use], ref.labels.success[use]
    else:
        lab = label_states(teacher, visited[use], executor=executor, chunk_size=config.label_chunk)
        lab_u, lab_ok = lab.controls, lab.success
    lab_ok = lab_ok & np.all(np.isfinite(lab_u), axis=1)
    u_mpc, u_nn = lab_u[lab_ok], u_pol[use][lab_ok]
    err = np.sqrt(np.mean((u_mpc - u_nn) ** 2, axis=1)) if len(u_nn) else np.empty(0)
    keep = err <= np.quantile(err, 0.99) if len(err) else err.astype(bool)
    # rmse_expert_states: the policy's output at the states the MPC visits.
    ref_states, u_ref = ref.visited(), ref.controls.reshape(-1, nu)
    u_at_ref = u_ref if is_mpc else _policy_on(policy_act, plant, ref_states)
    ok_ref = ref.labels.success & np.all(np.isfinite(u_at_ref), axis=1)
    return {
        "rmse_policy_states": control_rmse(u_mpc, u_nn),
        "rmse_expert_states": control_rmse(u_ref[ok_ref], u_at_ref[ok_ref]),
        **_closed_loop(plant, ref, pol, target, teacher, config.diverged_scale),
        "states_visited": int(len(visited)),
        "states_excluded_diverged": int(far.sum()),
        "states_non_finite_control": int(bad_u.sum()),
        "mpc_label_failures": int(np.sum(~lab_ok)),
        "rmse_policy_states_without_worst_1pct": control_rmse(u_mpc[keep], u_nn[keep]),
        "control_error": summary(err, (("median", 50), ("p99", 99))),
    }


#: Results of :func:`_reference_holdable` in this process, by reference and check settings: the
#: check depends only on the MPC reference, which every evaluation of a DAgger run (and reproduce's
#: learner table) shares, so it is solved once per process, not once per evaluated policy.
_HOLDABLE: dict[tuple, tuple[dict, np.ndarray]] = {}


def _reference_holdable(teacher: Teacher, x0: np.ndarray, ref: Rollout, target: np.ndarray,
                        config: EvaluationConfig, simulator: Plant | None) -> tuple[dict, np.ndarray]:
    """:func:`ampc.evaluate.holdable.check_starts` on the MPC reference ``ref`` from ``x0``: the
    check's dict (without its mask) and the ``(n,)`` holdable mask."""
    plant = teacher.plant
    key = (reference_key(teacher, x0, config.steps, simulator), target.tobytes(),
           config.holdable_horizon or DEFAULT_HORIZON, config.holdable_random_guesses, config.seed)
    if key not in _HOLDABLE:
        sim = simulator or plant
        ok = episode_success(sim, ref.states, target)
        check = check_starts(sim, ref.states, ref.controls, ok, gain=lqr_gain(teacher),
                             horizon=key[2], random_guesses=config.holdable_random_guesses, seed=config.seed)
        _HOLDABLE[key] = (check, np.array(check.pop("holdable"), dtype=bool))
    check, holdable = _HOLDABLE[key]
    return dict(check), holdable.copy()


def _holdable(teacher: Teacher, x0: np.ndarray, runs: dict[str, Rollout], target: np.ndarray,
              config: EvaluationConfig, simulator: Plant | None, mpc_m: dict, pol_m: dict, fb_m: dict | None) -> None:
    """Which starts any controller could hold (:mod:`ampc.evaluate.holdable`), and each
    controller's success rate on those: the MPC's failures are told apart as the plant's or its own."""
    check, holdable = _reference_holdable(teacher, x0, runs["mpc"], target, config, simulator)
    mpc_m["holdable"] = check
    sim = simulator or teacher.plant

    def record(m: dict, ro: Rollout) -> None:
        ok = episode_success(sim, ro.states, target)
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
    own = executor is None
    executor = executor or make_executor(config.workers)
    try:
        ref = mpc_reference(teacher, x0, config.steps, executor, cache_dir=cache_dir, simulator=simulator)
    finally:
        if own:
            executor.close()
    target = target_half_widths(plant, target_set)
    check, _ = _reference_holdable(teacher, x0, ref, target, config, simulator)
    ok = episode_success(simulator or plant, ref.states, target)
    return {**check, "mpc_success_rate": float(np.mean(ok)), "episodes": int(len(ok))}


def fallback_labeller(teacher: Teacher, executor: Executor) -> Callable[[np.ndarray], Labels]:
    """MPC labels of a safety monitor's fallback rows, split over the executor's workers."""
    def label(states: np.ndarray) -> Labels:
        chunk = max(1, -(-len(states) // max(1, executor.workers)))
        return label_states(teacher, states, executor=executor, chunk_size=chunk)

    return label


def _latency(fn: Callable[[np.ndarray], object], states: np.ndarray, warmup: int = 3) -> np.ndarray:
    for x in states[:warmup]:
        fn(x)
    times = np.empty(len(states))
    for i, x in enumerate(states):
        start = time.perf_counter()
        fn(x)
        times[i] = time.perf_counter() - start
    return times


def _timing(policy_act: PolicyAct, teacher: Teacher, refs: Sequence[Rollout], config: EvaluationConfig,
            safety: SafetyConfig | None = None, timing_act: PolicyAct | None = None) -> dict:
    pool = np.concatenate([r.visited() for r in refs])
    pool = pool[np.all(np.isfinite(pool), axis=1)]
    n = min(config.timing_samples, len(pool))
    if n == 0:
        nan = {"median": float("nan"), "p95": float("nan")}
        return {"mpc": nan, "policy": nan, "speedup_median": float("nan"), "samples": 0}
    pick = np.random.default_rng([config.seed, 2]).choice(len(pool), size=n, replace=False)
    states = pool[pick]
    mpc_t = _latency(getattr(teacher, "solve", None) or (lambda x: teacher.label(x[None, :])), states)
    timed = timing_act if timing_act is not None else policy_act
    pol_t = mpc_t if isinstance(policy_act, str) else _latency(lambda x: timed(x[None, :]), states)
    mpc_s, pol_s = summary(mpc_t), summary(pol_t)
    out = {"mpc": mpc_s, "policy": pol_s, "speedup_median": mpc_s["median"] / pol_s["median"], "samples": n}
    if safety is not None:  # the checks' overhead, and MPC solves where they fail (in this process)
        monitor = SafetyMonitor(policy=policy_act, teacher=teacher, config=safety)
        out["policy_with_fallback"] = summary(_latency(lambda x: monitor.act(x[None, :]), states))
    return out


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
        :func:`ampc.policy.numpy_runtime`) so that the speed-up is the one a user gets, not the
        PyTorch call overhead.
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
    states = states if states is not None else evaluation_states(plant, config)
    target = target_half_widths(plant, target_set)
    own = executor is None
    executor = executor or make_executor(config.workers)
    mpc_m, pol_m, fb_m, rollouts = {}, {}, {}, {}
    monitor = None
    if safety is not None:
        monitor = SafetyMonitor(policy=policy_act, teacher=teacher, config=safety,
                                label=fallback_labeller(teacher, executor))
    try:
        for region, x0 in states.items():
            ref = mpc_reference(teacher, x0, config.steps, executor, cache=reference_cache,
                                cache_dir=cache_dir, simulator=simulator)
            pol = ref if isinstance(policy_act, str) else rollout(
                policy_act, plant, x0, config.steps, simulator=simulator)
            rollouts[region] = {"mpc": ref, "policy": pol}
            mpc_m[region] = _mpc_region(plant, ref, target, teacher, config.diverged_scale)
            pol_m[region] = _policy_region(plant, ref, pol, policy_act, executor, config, target, teacher)
            if monitor is not None:
                run = monitored_rollout(monitor, x0, config.steps, simulator=simulator)
                rollouts[region]["policy_with_fallback"] = run.rollout
                fb_m[region] = {**_closed_loop(plant, ref, run.rollout, target, teacher, config.diverged_scale),
                                **run.summary()}
            if config.holdable_horizon > 0 and len(x0) and np.all(plant.in_box(x0)):
                _holdable(teacher, x0, rollouts[region], target, config, simulator,
                          mpc_m[region], pol_m[region], fb_m.get(region))
    finally:
        if own:
            executor.close()
    timing = _timing(policy_act, teacher, [r["mpc"] for r in rollouts.values()], config, safety, timing_act)
    metrics = {
        "plant": plant.name,
        "evaluation": {
            "episodes": {r: int(len(states.get(r, ()))) for r in ("inside", "outside")},
            "steps": config.steps, "seed": config.seed, "timing_samples": timing.pop("samples"),
            "target_set": target.tolist(), "diverged_scale": config.diverged_scale,
            "simulator": None if simulator is None else simulator.describe(),
        },
        "mpc": mpc_m,
        "policy": pol_m,
        "time_per_step_s": timing,
        "teacher": teacher.describe(),
    }
    if monitor is not None:
        metrics["policy_with_fallback"] = fb_m
        metrics["safety"] = safety.to_dict()
    return Evaluation(json_ready(metrics), rollouts, states)
