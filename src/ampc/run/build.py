"""What a config builds before any stage runs: its teacher and its fresh policies."""

from __future__ import annotations

from ampc.errors import AmpcError
from ampc.plants import load_plant
from ampc.policy import Policy
from ampc.run.config import ExperimentConfig
from ampc.teacher import MPCTeacher, Teacher, load_teacher


def build_teacher(config: ExperimentConfig, *, progress: bool = False) -> Teacher:
    """The experiment's teacher: ``config.teacher`` (``module:function``), else ampc's MPC of
    ``config.plant``: the OCP of ``[ocp]``, solved as ``[mpc]`` says.  Building an MPC compiles its
    functions the first time a problem is seen (about a minute, cached on disk); the console says so."""

    def build() -> Teacher:
        if config.teacher:
            return load_teacher(config.teacher)
        # [parameters]: the OCP declares them (a plant parameter enters its model)
        return MPCTeacher(config.ocp.build(load_plant(config.plant), config.parameters), config.mpc)

    if not progress:
        return build()
    from rich.console import Console

    with Console(stderr=True).status("building the teacher (the first build of an MPC compiles its functions, "
                                     "about a minute; cached on disk after)"):
        return build()


def labelling_teacher(teacher: Teacher) -> Teacher:
    """``teacher`` labelling with sensitivities, for Sobolev training (ampc's MPC teacher only;
    another teacher: one line, what to do)."""
    if not isinstance(teacher, MPCTeacher):
        raise AmpcError("[train] sobolev_weight and augment_points need the labels' sensitivities, which only "
                        f"ampc's MPC teacher computes (this teacher is a {type(teacher).__name__}): use it, or set "
                        "both to 0 in [train]")
    return teacher.with_sensitivities()


def new_policy_factory(plant, config: ExperimentConfig, parameters: tuple = ()):
    """Fresh policies of ``plant``; with ``parameters`` (the teacher's OCP's) their inputs are ``[x, p]``."""
    def make() -> Policy:
        import torch

        torch.manual_seed(config.seed)
        extra = {"parameter_names": [p.name for p in parameters], "parameter_units": [p.unit for p in parameters],
                 "parameter_ranges": [(p.low, p.high) for p in parameters]} if parameters else {}
        return Policy.from_plant(plant, hidden=tuple(config.policy.hidden), activation=config.policy.activation,
                                 plant_ref=None if config.teacher else config.plant, **extra)

    return make


def demo_config() -> ExperimentConfig:
    """DAgger on the bicycle, small enough for a few minutes on two cores."""
    return ExperimentConfig(name="demo", learner="dagger").with_updates(
        data={"steps": 100},
        dagger={"iterations": 5, "episodes_per_iteration": 20, "steps": 100, "d0_episodes": 100,
                "evaluate_every": 1},
        evaluation={"episodes_inside": 50, "episodes_outside": 50, "steps": 100, "timing_samples": 100},
    )
