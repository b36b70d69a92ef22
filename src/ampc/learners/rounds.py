"""The one round loop of the interactive learners (DAgger, the falsifier).

Both learn in rounds over one aggregated data set; they differ only in *which states* each round
adds.  The loop, in the order of the papers' pseudo-code:

1. round 0: roll out the teacher for ``d0_episodes`` episodes (D0); train a fresh policy on it;
2. round i = 1..N: ask the learner's ``propose(i, policy, rng)`` for the round's states (DAgger:
   the states its beta-mixture visits; the falsifier: the trajectories of the counterexamples it
   finds).  A proposal marked ``stop`` ends the loop (a falsifier that found nothing): the last
   policy stands;
3. drop non-finite states and those beyond ``max_box_scale`` x the box; label the rest with the
   teacher, in resumable chunks;
4. aggregate: D_i = D_{i-1} + the new rows (tagged ``iteration=i``);
5. retrain (fine-tune pi_{i-1}, or from scratch) on D_i; save pi_i to ``run_dir/iterations/itNN/``.

``state.json`` in the run directory records the finished rounds and what each one did, so an
interrupted run continues from the last round that finished.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ampc import jobs
from ampc.data import Dataset
from ampc.files import atomic_write_text
from ampc.errors import AmpcError
from ampc.learn import TrainConfig
from ampc.learners.common import fit, save, training_data
from ampc.learners.config import DataConfig
from ampc.parallel import Executor
from ampc.policy import Policy, load_policy
from ampc.sim import teacher_parameter_names
from ampc.teacher import Teacher

RETRAIN = ("finetune", "scratch")


@dataclass(frozen=True)
class RoundStates:
    """What one round adds: states ``(n, nx)`` with their episode and step, and a record.

    :param states: the states to label.
    :param episode: episode index of each state (the validation split holds out whole episodes).
    :param step: step of each state within its episode.
    :param info: what the round did (written to ``state.json`` and the round's sidecar).
    :param stop: the learner found nothing to add (a falsifier without a counterexample): the
        loop records ``info`` and stops; the last policy stands.
    :param params: ``(n, np)`` the parameters of each state's episode, labelled with it (a
        teacher whose OCP declares parameters); ``None`` without.
    :param labeller: the teacher that labels this round's states (``None``: the loop's own), such
        as DAgger's multi-start teacher anchored at the current policy.
    """

    states: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    info: dict = field(default_factory=dict)
    stop: bool = False
    params: np.ndarray | None = None
    labeller: Teacher | None = None

    @staticmethod
    def nothing(info: dict) -> "RoundStates":
        """A proposal that stops the loop."""
        return RoundStates(np.empty((0, 0)), np.empty(0, np.int64), np.empty(0, np.int64), info, stop=True)


#: ``propose(i, policy, rng) -> RoundStates``.
Propose = Callable[[int, Policy, np.random.Generator], RoundStates]


@dataclass(frozen=True, kw_only=True)
class RoundLoop:
    """What a round learner's own settings tell the loop (no defaults here: they are the learner's
    config's, e.g. :class:`ampc.learners.dagger.DaggerConfig`).

    :param rounds: rounds after D0.
    :param d0_episodes: teacher episodes of D0.
    :param d0_steps: steps per D0 episode.
    :param retrain: ``finetune`` (continue from pi_{i-1}) or ``scratch``.
    :param max_box_scale: states beyond this multiple of the box are not labelled (``None``:
        every finite state is).
    """

    rounds: int
    d0_episodes: int
    d0_steps: int
    retrain: str
    max_box_scale: float | None

    def __post_init__(self) -> None:
        if self.retrain not in RETRAIN:
            raise AmpcError(f"unknown retrain mode {self.retrain!r}: use finetune or scratch")


def read_state(run_dir: Path) -> dict:
    """The round loop's record of a run directory (empty for a new run)."""
    path = Path(run_dir) / "state.json"
    return json.loads(path.read_text()) if path.exists() else {"finished": []}


def last_round(run_dir: Path) -> int:
    """The last round of a run directory that trained a policy."""
    finished = read_state(Path(run_dir))["finished"]
    if not finished:
        raise AmpcError(f"{run_dir} has no finished round")
    return max(finished)


def learn_in_rounds(
    *, teacher: Teacher, loop: RoundLoop, data: DataConfig, dataset: Dataset, new_policy: Callable[[], Policy],
    train_config: TrainConfig, run_dir: Path, propose: Propose, source: str, seed: int,
    executor: Executor | None = None, on_round: Callable[[int, Policy, dict], None] | None = None,
    progress: bool = False, record_key: str = "round",
) -> Policy:
    """Run the round loop of the module docstring; returns the last policy.

    :param teacher: labels D0 and every round's states.
    :param dataset: the aggregated data set.
    :param new_policy: makes a fresh, untrained policy (round 0; ``retrain="scratch"``).
    :param train_config: the trainer's settings, every round.
    :param run_dir: the run directory (``iterations/itNN/``, ``state.json``).
    :param loop: the learner's rounds, D0, retraining and labelling bound (:class:`RoundLoop`).
    :param data: ``[data]``: the share of each round's episodes held out (``validation_fraction``)
        and the episodes per chunk of D0 (``chunk_episodes``).
    :param propose: the learner's states of round ``i`` (see :data:`Propose`).
    :param source: the data set's ``source`` tag of the rounds' rows (``dagger``, ``falsifier``).
    :param seed: seeds D0 and each round's generator ``default_rng([seed, i])``.
    :param executor: runs the teacher's solves.
    :param on_round: called as ``on_round(i, policy, info)`` after each new round that trained a
        policy; not called again for rounds finished in an earlier run.
    :param progress: show progress bars.
    :param record_key: the key of the round's record in the policy sidecar (``dagger``, ``falsify``).
    """
    plant = teacher.plant
    names = teacher_parameter_names(teacher)
    run_dir = Path(run_dir)
    state = read_state(run_dir)
    it_dir = lambda i: run_dir / "iterations" / f"it{i:02d}"  # noqa: E731
    policy: Policy | None = None

    def record(i: int, info: dict) -> None:
        state.setdefault("iterations", {})[str(i)] = info
        atomic_write_text(run_dir / "state.json", json.dumps(state, indent=2))

    for i in range(loop.rounds + 1):
        if i in state["finished"]:
            policy = load_policy(it_dir(i) / "policy")  # finished in an earlier run
            continue
        if state.get("stopped") is not None:
            break  # an earlier run's learner proposed nothing at this round
        info: dict = {"iteration": i, "labels_added": 0, "states_not_labelled": 0}
        if i == 0:
            # 1. D0: teacher rollouts; a fresh policy
            jobs.collect(teacher, dataset, episodes=loop.d0_episodes, steps=loop.d0_steps, region="inside", seed=seed,
                         executor=executor, chunk_episodes=data.chunk_episodes, progress=progress)
            info["labels_added"] = dataset.rows
            policy = new_policy()
        else:
            # 2. the learner's states of this round
            proposal = propose(i, policy, np.random.default_rng([seed, i]))
            info.update(proposal.info)
            if proposal.stop:
                state["stopped"] = i
                record(i, info)
                break
            # 3. label what is finite and near the box
            visited = np.asarray(proposal.states, dtype=float).reshape(-1, plant.nx)
            keep = np.all(np.isfinite(visited), axis=1)
            if loop.max_box_scale is not None:
                keep &= plant.in_box(visited, scale=loop.max_box_scale)
            info.update(labels_added=int(keep.sum()), states_not_labelled=int((~keep).sum()))
            params = None
            if names:
                if proposal.params is None:
                    raise AmpcError(f"round {i}: the teacher's OCP declares parameters {', '.join(names)}, but the "
                                    "learner proposed states without them")
                params = np.asarray(proposal.params, dtype=float).reshape(len(visited), len(names))[keep]
            # 4. aggregate into the one data set
            jobs.label_into(proposal.labeller or teacher, dataset, visited[keep], source=source, seed=seed, iteration=i,
                            key_prefix=f"{source}-it{i:03d}", executor=executor,
                            episode=np.asarray(proposal.episode)[keep], step=np.asarray(proposal.step)[keep],
                            progress=progress, params=params)
            if loop.retrain == "scratch":
                policy = new_policy()
        # 5. retrain on the aggregate
        split = training_data(dataset, plant, train_config, data.validation_fraction, names, max_iteration=i)
        fitted = fit(policy, split, train_config, log_path=it_dir(i) / "train_log.csv", progress=progress,
                     teacher=teacher)
        info.update(train_size=split.sizes["train"], validation_size=split.sizes["validation"],
                    train_loss=fitted.train_loss, val_loss=fitted.val_loss, seconds=fitted.seconds)
        if split.train_jacobians is not None:  # Sobolev training: the training rows with a sensitivity
            info["sensitivity_rows"] = _finite_rows(split.train_jacobians)
        save(policy, it_dir(i) / "policy", dataset=dataset, result=fitted, extra={record_key: info})
        state["finished"] = sorted(set(state["finished"]) | {i})
        record(i, info)
        if on_round is not None:
            on_round(i, policy, info)
    assert policy is not None
    return policy


def _finite_rows(jacobians: np.ndarray) -> int:
    """The rows of ``(n, nu, nx)`` sensitivities that enter the Jacobian term (finite: not degenerate)."""
    return int(np.all(np.isfinite(jacobians.reshape(len(jacobians), -1)), axis=1).sum())


__all__ = ["RETRAIN", "Propose", "RoundLoop", "RoundStates", "last_round", "learn_in_rounds", "read_state"]
