"""DAgger (Ross, Gordon and Bagnell 2011) with the MPC as the expert, as in the report.

1. Iteration 0: roll out the MPC (beta_0 = 1) for ``d0_episodes`` episodes: data set D0;
   train policy pi_0 on it.
2. Iteration i = 1..N: roll out the mixture ``beta_i * MPC + (1 - beta_i) * pi_{i-1}`` for
   ``episodes_per_iteration`` episodes;
3. label every visited state with the MPC;
4. aggregate: D_i = D_{i-1} + the new labelled states (one data set, rows tagged ``iteration=i``);
5. retrain (fine-tune pi_{i-1}, or from scratch) on D_i: pi_i.

The beta schedule is a callable ``beta(i) -> [0, 1]`` (:func:`beta_schedule` parses the config's
string).  Every iteration's policy is kept under ``iterations/itNN/``; ``state.json`` records the
finished iterations, so an interrupted run continues from the last one that finished.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa

from ampc import jobs
from ampc.data import Dataset, sample_initial_states
from ampc.data.dataset import atomic_write_text
from ampc.learn import TrainConfig
from ampc.learners.common import fit, save, split_by_episode
from ampc.parallel import Executor, cached_teacher
from ampc.plants import Plant
from ampc.policy import Policy, load_policy
from ampc.sim import rollout
from ampc.teacher import MPCConfig

BetaSchedule = Callable[[int], float]


def beta_schedule(spec: str) -> BetaSchedule:
    """``first`` (1 at iteration 0, then 0), ``linear:K`` (max(0, 1 - i/K)), ``exponential:p`` (p**i)."""
    from ampc.errors import AmpcError

    if spec == "first":
        return lambda i: 1.0 if i == 0 else 0.0
    m = re.fullmatch(r"(linear|exponential):([0-9.eE+-]+)", spec or "")
    if m:
        value = float(m.group(2))
        if m.group(1) == "linear" and value > 0:
            return lambda i: max(0.0, 1.0 - i / value)
        if m.group(1) == "exponential" and 0 <= value <= 1:
            return lambda i: value**i
    raise AmpcError(f"unknown beta schedule {spec!r}: use first, linear:K (K > 0) or exponential:p (0 <= p <= 1)")


def mixture(policy: Policy, plant: Plant, teacher: MPCConfig, beta: float, rng: np.random.Generator):
    """Per step and episode, the MPC's control with probability ``beta``, else the policy's."""
    if beta <= 0:
        return policy.act
    expert = cached_teacher(plant, teacher)

    def act(states: np.ndarray) -> np.ndarray:
        u = policy.act(states)
        use_mpc = rng.random(len(states)) < beta
        if use_mpc.any():
            u[use_mpc] = expert.label(states[use_mpc]).controls
        return u

    return act


def rollout_starts(plant: Plant, n: int, region: str, rng: np.random.Generator) -> np.ndarray:
    """Initial states of one iteration's rollouts.

    ``inside`` and ``outside`` are :func:`ampc.data.sampling.sample_initial_states`'s regions;
    ``mixed`` draws the first half of the episodes inside B and the rest outside it (in 1.5 x B),
    so that the aggregate covers the states both kinds of start visit.
    """
    if region != "mixed":
        return sample_initial_states(plant, n, region, rng)
    inside = sample_initial_states(plant, (n + 1) // 2, "inside", rng)
    return np.concatenate([inside, sample_initial_states(plant, n // 2, "outside", rng)])


def _state(run_dir: Path) -> dict:
    path = run_dir / "state.json"
    return json.loads(path.read_text()) if path.exists() else {"finished": []}


def dagger(
    *, plant: Plant, teacher: MPCConfig, dataset: Dataset, new_policy: Callable[[], Policy],
    train_config: TrainConfig, run_dir: Path, iterations: int = 10, d0_episodes: int = 200,
    episodes_per_iteration: int = 40, steps: int = 250, beta: BetaSchedule = beta_schedule("first"),
    retrain: str = "finetune", rollout_region: str = "inside", validation_fraction: float = 0.2,
    max_box_scale: float | None = None, seed: int = 0, chunk_episodes: int = 20,
    executor: Executor | None = None, on_iteration: Callable[[int, Policy, dict], None] | None = None,
    progress: bool = False,
) -> Policy:
    """Run DAgger; returns the last policy.  Policies go to ``run_dir/iterations/itNN/``.

    :param plant: the plant.
    :param teacher: the MPC's settings (the expert).
    :param dataset: the aggregated data set (D0 and every iteration's labelled states).
    :param new_policy: makes a fresh, untrained policy (iteration 0; ``retrain="scratch"``).
    :param train_config: the trainer's settings, used at every iteration.
    :param run_dir: the run directory.
    :param iterations: iterations after D0 (report: 10).
    :param d0_episodes: MPC episodes of D0 (report: 200 = 40k train + 10k validation).
    :param episodes_per_iteration: rollouts per iteration (report: 40 = 8k + 2k).
    :param steps: steps per episode.
    :param beta: the beta schedule, ``beta(i)`` = probability of the MPC's control at iteration i.
    :param retrain: ``finetune`` (continue from pi_{i-1}) or ``scratch``.
    :param rollout_region: where each iteration's initial states are drawn: ``inside``,
        ``outside`` or ``mixed`` (half and half; see :func:`rollout_starts`).
    :param validation_fraction: share of each iteration's episodes held out.
    :param max_box_scale: states beyond this multiple of the box are not labelled (``None``: all
        finite states are).
    :param seed: seeds D0, each iteration's initial states and the beta mixture.
    :param chunk_episodes: episodes per chunk of D0.
    :param executor: runs the MPC solves.
    :param on_iteration: called as ``on_iteration(i, policy, info)`` after each new iteration
        (evaluation, plots); not called again for iterations finished in an earlier run.
    :param progress: show progress bars.
    """
    run_dir = Path(run_dir)
    state = _state(run_dir)
    it_dir = lambda i: run_dir / "iterations" / f"it{i:02d}"  # noqa: E731
    policy: Policy | None = None

    def retrain_on_aggregate(i: int, policy: Policy, dropped: int) -> dict:
        table = dataset.table()
        table = table.filter(pa.array(table.column("iteration").to_numpy() <= i))
        split = split_by_episode(table, plant.state_names, plant.control_names, validation_fraction)
        result = fit(policy, split, train_config, log_path=it_dir(i) / "train_log.csv", progress=progress)
        info = {"iteration": i, "train_size": split.sizes["train"], "validation_size": split.sizes["validation"],
                "train_loss": result.train_loss, "val_loss": result.val_loss, "seconds": result.seconds,
                "beta": beta(i), "states_not_labelled": dropped}
        save(policy, it_dir(i) / "policy", dataset=dataset, result=result, extra={"dagger": info})
        state["finished"] = sorted(set(state["finished"]) | {i})
        state.setdefault("iterations", {})[str(i)] = info
        atomic_write_text(run_dir / "state.json", json.dumps(state, indent=2))
        return info

    for i in range(iterations + 1):
        if i in state["finished"]:
            policy = load_policy(it_dir(i) / "policy")  # finished in an earlier run
            continue
        dropped = 0
        if i == 0:
            # 1. D0: MPC rollouts (beta_0 = 1); train pi_0
            jobs.collect(plant, teacher, dataset, episodes=d0_episodes, steps=steps, region="inside",
                         seed=seed, executor=executor, chunk_episodes=chunk_episodes, progress=progress)
            policy = new_policy()
        else:
            # 2. roll out the beta-mixture of the MPC and the current policy
            rng = np.random.default_rng([seed, i])
            x0 = rollout_starts(plant, episodes_per_iteration, rollout_region, rng)
            run = rollout(mixture(policy, plant, teacher, beta(i), rng), plant, x0, steps)
            visited = run.visited()
            episode = np.repeat(np.arange(episodes_per_iteration), steps)
            step = np.tile(np.arange(steps), episodes_per_iteration)
            keep = np.all(np.isfinite(visited), axis=1)
            if max_box_scale is not None:
                keep &= plant.in_box(visited, scale=max_box_scale)
            dropped = int((~keep).sum())
            # 3.-4. label every visited state with the MPC, aggregate into the one data set
            jobs.label_into(plant, teacher, dataset, visited[keep], source="dagger", seed=seed, iteration=i,
                            key_prefix=f"dagger-it{i:03d}", executor=executor, episode=episode[keep],
                            step=step[keep], progress=progress)
            # 5. retrain on the aggregate
            if retrain == "scratch":
                policy = new_policy()
        info = retrain_on_aggregate(i, policy, dropped)
        if on_iteration is not None:
            on_iteration(i, policy, info)
    assert policy is not None
    return policy
