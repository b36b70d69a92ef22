"""Differentiable predictive control from scratch: a policy trained on the closed loop alone.

No teacher is solved and no label is used: a freshly initialised network (the experiment's
``[policy]``) is trained on the closed-loop objective of :mod:`ampc.learners.finetune` -- the
OCP's stage and terminal costs over H-step rollouts of the plant's differentiable model, the
penalties on the box, the success envelope and the path constraints -- from start states drawn
uniformly in ``uniform_scale`` x B and, for a quarter of each stage, the falsifier's failing starts
of the current policy (policy rollouts only), through a horizon curriculum (neuromancer's DPC;
Drgona et al. 2022).  The teacher is needed only for its OCP, and by the run layer for the
evaluation against the MPC.

Settings: the ``[dpc]`` table, :class:`DPCConfig` -- fine-tuning's settings with DPC's defaults
(a learning rate of 1e-3 and 190 epochs a stage, where fine-tuning nudges a trained policy with
1e-4 and 20).  On the bicycle it holds more of 1000 fresh starts than the MPC it never asked, at a
closed-loop cost 6-10% above the MPC's (docs/results/finetune.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ampc.learners.base import LearnerResult, LearnerSpec, RunContext
from ampc.learners.finetune import FinetuneConfig, FinetuneError, finetune

#: The random stream of a DPC run: ``default_rng([seed, DPC_STREAM])`` (the fresh weights are the
#: run layer's, from ``seed``).
DPC_STREAM = 9


@dataclass(frozen=True)
class DPCConfig(FinetuneConfig):
    """:class:`~ampc.learners.finetune.FinetuneConfig` for a network trained from scratch: the same
    keys and meanings, with larger steps and more of them, and starts drawn over 1.5 x B with a
    quarter from the falsifier.  There is no data set: ``imitation_weight`` and ``dataset_share``
    must stay 0 and ``start`` empty (use ``ampc finetune`` for a trained run's policy)."""

    epochs: int | tuple[int, ...] = 190
    learning_rate: float = 1e-3
    imitation_weight: float = 0.0
    dataset_share: float = 0.0
    falsifier_share: float = 0.25
    uniform_scale: float = 1.5

    def __post_init__(self) -> None:
        super().__post_init__()
        problems = []
        if self.start:
            problems.append(f"start must be empty: dpc trains a fresh network (to fine-tune the policy of "
                            f"{self.start}, run `ampc finetune --policy {self.start}`)")
        if self.imitation_weight:
            problems.append(f"imitation_weight must be 0: dpc has no labels to imitate, got {self.imitation_weight}")
        if self.dataset_share:
            problems.append(f"dataset_share must be 0: dpc has no data set, got {self.dataset_share}")
        if problems:
            raise FinetuneError("dpc: " + "; ".join(problems))


def _run(ctx: RunContext) -> LearnerResult:
    """DPC as an experiment: a fresh policy, trained on the closed loop; the run layer evaluates
    and reports it like any other."""
    from ampc.files import atomic_write_text

    cfg = ctx.config
    rng = np.random.default_rng([cfg.seed, DPC_STREAM])
    policy, log = finetune(ctx.new_policy(), ocp=ctx.teacher, settings=cfg.dpc, rng=rng)
    atomic_write_text(ctx.run_dir / "dpc.json", json.dumps(log.to_dict(), indent=2))
    return LearnerResult(policy=policy, dataset=ctx.run_dataset(), info={"dpc_seconds": log.seconds, "labels": 0})


LEARNER = LearnerSpec(name="dpc", command="dpc", run=_run, section="dpc", settings=DPCConfig, data_keys=(),
                      summary="Differentiable predictive control: train a fresh policy on the closed loop of the "
                              "plant's differentiable model (the OCP's costs and penalties), with no MPC solve and "
                              "no label.")


__all__: Sequence[str] = ("DPCConfig", "DPC_STREAM")
