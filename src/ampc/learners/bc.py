"""Behaviour Cloning (BC): supervised learning on the MPC's own closed-loop trajectories.

The report's recipe, top to bottom:

1. roll out the MPC in closed loop from ``episodes`` initial states inside the training box;
2. every visited state, labelled with the MPC's control, is a training sample;
3. train the network on them (5 epochs), holding out the last episodes for validation.

With parameters (a teacher whose OCP declares them) each episode draws its own, and the network
learns from ``(x, p)``.
"""

from __future__ import annotations

from pathlib import Path

from ampc import jobs
from ampc.data import Dataset
from ampc.learn import TrainConfig, TrainResult
from ampc.learners.base import LearnerResult, LearnerSpec, RunContext
from ampc.learners.common import episodes_up_to, fit, training_data
from ampc.learners.config import DataConfig
from ampc.parallel import Executor
from ampc.policy import Policy
from ampc.sim import teacher_parameter_names
from ampc.teacher import Teacher


def behaviour_cloning(
    teacher: Teacher, data: DataConfig = DataConfig(), *, dataset: Dataset, policy: Policy,
    train_config: TrainConfig, seed: int = 0, executor: Executor | None = None, log_path: Path | None = None,
    progress: bool = False,
) -> TrainResult:
    """Train ``policy`` by BC on ``data.episodes`` MPC rollouts (collected into ``dataset`` if missing).

    :param teacher: the expert (any :class:`ampc.teacher.Teacher`).
    :param data: ``[data]``: episodes, steps, region, the held-out share, episodes per chunk
        (every default and its meaning: :class:`ampc.learners.common.DataConfig`).
    :param dataset: where the rollouts are (or will be) stored; a larger collection with the
        same seed is reused, taking its first ``episodes`` episodes.
    :param policy: the network to train (in place).
    :param train_config: the trainer's settings.
    :param seed: seed of the initial states.
    :param executor: runs the MPC solves.
    :param log_path: per-epoch CSV log.
    :param progress: show progress bars.
    """
    plant = teacher.plant
    # 1. MPC rollouts (only the missing chunks are computed)
    jobs.collect(teacher, dataset, episodes=data.episodes, steps=data.steps, region=data.region, seed=seed,
                 executor=executor, chunk_episodes=data.chunk_episodes, progress=progress)
    # 2. the visited states and their labels
    #    (in memory where they fit [train] memory_budget, else streamed from the chunks)
    split = training_data(dataset, plant, train_config, data.validation_fraction, teacher_parameter_names(teacher),
                          keys=episodes_up_to(dataset, data.episodes))
    # 3. supervised learning
    return fit(policy, split, train_config, log_path=log_path, progress=progress, teacher=teacher)


def _run(ctx: RunContext) -> LearnerResult:
    """BC as an experiment: the shared data set of teacher rollouts, then training."""
    cfg, d = ctx.config, ctx.config.data
    rollouts = ctx.shared_dataset(f"rollouts-{d.region}-seed{cfg.seed}", {
        "job": "mpc_rollouts", "steps": d.steps, "region": d.region, "seed": cfg.seed,
        "chunk_episodes": d.chunk_episodes})
    policy = ctx.new_policy()
    result = behaviour_cloning(ctx.teacher, d, dataset=rollouts, policy=policy, train_config=ctx.train_config,
                               seed=cfg.seed, executor=ctx.executor, log_path=ctx.run_dir / "train_log.csv",
                               progress=ctx.progress)
    return LearnerResult(policy=policy, dataset=rollouts, training=result)


LEARNER = LearnerSpec(name="bc", command="train", run=_run,
                      summary="Behaviour cloning on closed-loop teacher rollouts (settings: the TOML table data).")
