"""Typed experiment configuration, loaded from TOML; every default in one place.

An experiment file (see ``configs/report/``) has top-level keys and one table per stage::

    name = "dagger"          # a label for reports
    learner = "dagger"       # bc | perturbed | dagger | falsify
    plant = "bicycle"        # built-in name or module:factory
    seed = 0                 # seeds data, training and DAgger rollouts

    [mpc]        # the teacher (ampc.teacher.MPCConfig)
    [data]       # MPC rollouts: BC's data set, DAgger's D0
    [perturb]    # perturbed BC
    [dagger]     # DAgger iterations
    [falsify]    # the counterexample-guided learner (falsifier rounds)
    [policy]     # network architecture
    [train]      # the one trainer (ampc.learn.TrainConfig)
    [evaluation] # the one evaluator

Unknown keys are errors (a typo must not silently fall back to a default).  The config as run is
written to each run directory as ``config.toml``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ampc.errors import AmpcError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MPCSection(_Section):
    """The teacher; fields of :class:`ampc.teacher.MPCConfig`."""

    horizon: int = Field(20, ge=1)
    q: list[float] | None = None
    r: list[float] | None = None
    slack_quadratic: float = 1e3
    slack_linear: float = 1e2
    solver: Literal["fatrop", "ipopt", "sqpmethod"] = "fatrop"
    tol: float = 1e-10
    max_iter: int = Field(200, ge=1)
    guesses: list[Literal["lqr", "zero"]] = ["lqr"]
    jit: bool | None = None
    fallback: Literal["fatrop", "ipopt", "sqpmethod"] | None = "ipopt"
    fatrop_tol: float = Field(1e-9, gt=0)
    fatrop_max_iter: int = Field(50, ge=1)
    presolve: bool = True
    polish: bool = True
    refine: bool = True
    refine_tol: float = Field(1e-3, gt=0)
    refine_max_iter: int = Field(15, ge=1)

    def build(self):
        from ampc.teacher import MPCConfig

        d = self.model_dump()
        d["guesses"] = tuple(d["guesses"])
        for k in ("q", "r"):
            d[k] = tuple(d[k]) if d[k] is not None else None
        return MPCConfig(**d)


class DataSection(_Section):
    """Closed-loop MPC rollouts (BC's data set; DAgger's D0).

    :param episodes: number of episodes (report: 1600 / 3200 / 5600 for BC, 200 for D0).
    :param steps: steps per episode (report: 250).
    :param region: where initial states are drawn.
    :param validation_fraction: share of *episodes* held out for validation (the last ones).
    :param chunk_episodes: episodes per chunk file (unit of resumption).
    """

    episodes: int = Field(1600, ge=1)
    steps: int = Field(250, ge=1)
    region: Literal["inside", "outside"] = "inside"
    validation_fraction: float = Field(0.2, ge=0, lt=1)
    chunk_episodes: int = Field(20, ge=1)


class PerturbSection(_Section):
    """Perturbed BC: Gaussian noise on a BC data set's states, relabelled by the MPC.

    :param sigma: noise standard deviation per state, as a fraction of the box half-width.
    :param include_clean: also train on the unperturbed states and their labels.
    """

    sigma: float = Field(0.1, ge=0)
    include_clean: bool = False


class DaggerSection(_Section):
    """DAgger (SPEC section 4).

    :param iterations: iterations after D0 (report: 10).
    :param episodes_per_iteration: rollouts of the current policy per iteration (report: 40).
    :param steps: steps per rollout.
    :param beta: the beta schedule: ``first`` (1 at iteration 0, 0 after: the default),
        ``linear:K`` (1 - i/K, clipped at 0) or ``exponential:p`` (p**i).
    :param retrain: ``finetune`` (continue from the last policy) or ``scratch`` (fresh weights).
    :param rollout_region: where each iteration's initial states are drawn.
    :param max_box_scale: states beyond this multiple of the box are not labelled (``None``:
        every finite state is labelled).
    :param evaluate_every: evaluate the policy of every k-th iteration (and the last), for the
        RMSE-per-iteration table (report: every 2nd).
    :param d0_episodes: MPC episodes of D0 (report: 200); ``[data]`` gives their steps.
    """

    iterations: int = Field(10, ge=0)
    episodes_per_iteration: int = Field(40, ge=1)
    steps: int = Field(250, ge=1)
    beta: str = "first"
    retrain: Literal["finetune", "scratch"] = "finetune"
    rollout_region: Literal["inside", "outside", "mixed"] = "inside"
    max_box_scale: float | None = None
    evaluate_every: int = Field(2, ge=1)
    d0_episodes: int = Field(200, ge=1)

    @field_validator("beta")
    @classmethod
    def _beta(cls, v: str) -> str:
        from ampc.learners.dagger import beta_schedule

        beta_schedule(v)  # raises on a bad spec
        return v


class FalsifySection(_Section):
    """The counterexample-guided learner (:mod:`ampc.learners.falsify`): D0, then rounds of
    falsify, label the counterexample trajectories, aggregate, retrain.

    :param rounds: rounds after D0, at most (the learner stops when a round finds nothing).
    :param d0_episodes: MPC episodes of D0 (as DAgger's: 200); ``[data]`` gives their steps.
    :param region: where the falsifier searches initial states (``inside`` or ``outside``).
    :param budget: closed-loop rollouts the falsifier may spend per round.
    :param steps: episode length of the search and of the labelled trajectories.
    :param sample_fraction: share of the budget spent on random samples (the rest: gradient ascent).
    :param top_k: near misses moved by gradient ascent.
    :param step_size: gradient step, a fraction of the box half-width.
    :param temperature: smoothing of the ascended failure measure (0: hard max).
    :param margin: failure measure at which an ascended state stops moving.
    :param max_counterexamples: counterexample trajectories labelled per round (a seeded random
        subset when more are found): at most ``max_counterexamples * steps`` labels per round.
    :param retrain: ``finetune`` (continue from the last policy) or ``scratch`` (fresh weights).
    :param max_box_scale: trajectory states beyond this multiple of the box are not labelled
        (``None``: every finite state is).
    :param evaluate_every: evaluate the policy of every k-th round (and the last).
    """

    rounds: int = Field(10, ge=0)
    d0_episodes: int = Field(200, ge=1)
    region: Literal["inside", "outside"] = "inside"
    budget: int = Field(2048, ge=1)
    steps: int = Field(250, ge=1)
    sample_fraction: float = Field(0.5, gt=0, le=1)
    top_k: int = Field(32, ge=1)
    step_size: float = Field(0.05, gt=0)
    temperature: float = Field(0.01, ge=0)
    margin: float = Field(0.05, ge=0)
    max_counterexamples: int = Field(40, ge=1)
    retrain: Literal["finetune", "scratch"] = "finetune"
    max_box_scale: float | None = Field(1.5, gt=0)
    evaluate_every: int = Field(2, ge=1)

    def build(self):
        """The falsifier's settings (:class:`ampc.learners.falsify.FalsifierSettings`)."""
        from ampc.learners.falsify import FalsifierSettings

        return FalsifierSettings(region=self.region, budget=self.budget, steps=self.steps,
                                 sample_fraction=self.sample_fraction, top_k=self.top_k, step_size=self.step_size,
                                 temperature=self.temperature, margin=self.margin)


class PolicySection(_Section):
    """Network architecture (SPEC section 4)."""

    hidden: list[int] = [512, 512]
    activation: Literal["relu", "tanh"] = "relu"


class TrainSection(_Section):
    """The one trainer; fields of :class:`ampc.learn.TrainConfig` (seed comes from the top level)."""

    epochs: int = Field(5, ge=1)
    batch_size: int = Field(256, ge=1)
    learning_rate: float = Field(1e-3, gt=0)
    lr_schedule: Literal["constant", "cosine", "step"] = "cosine"
    weight_decay: float = Field(0.0, ge=0)
    device: str = "cpu"

    def build(self, seed: int):
        from ampc.learn import TrainConfig

        return TrainConfig(seed=seed, validation_fraction=0.0, **self.model_dump())


class EvaluationSection(_Section):
    """The one evaluator (SPEC section 5)."""

    episodes_inside: int = Field(200, ge=0)
    episodes_outside: int = Field(200, ge=0)
    steps: int = Field(250, ge=1)
    seed: int = 0
    timing_samples: int = Field(200, ge=1)
    holdable_horizon: int = Field(60, ge=0)
    holdable_random_guesses: int = Field(24, ge=0)

    def build(self, workers: int | None = None):
        from ampc.evaluate import EvaluationConfig

        return EvaluationConfig(workers=workers, **self.model_dump())


class ExperimentConfig(_Section):
    """One experiment: a learner, its teacher, data, network, training and evaluation."""

    name: str = "experiment"
    learner: Literal["bc", "perturbed", "dagger", "falsify"] = "bc"
    plant: str = "bicycle"
    seed: int = 0
    mpc: MPCSection = MPCSection()
    data: DataSection = DataSection()
    perturb: PerturbSection = PerturbSection()
    dagger: DaggerSection = DaggerSection()
    falsify: FalsifySection = FalsifySection()
    policy: PolicySection = PolicySection()
    train: TrainSection = TrainSection()
    evaluation: EvaluationSection = EvaluationSection()

    def to_toml(self) -> str:
        return tomli_w.dumps(self.model_dump(exclude_none=True))

    def with_updates(self, **sections: dict) -> "ExperimentConfig":
        """A copy with some fields replaced, e.g. ``with_updates(data={"episodes": 10})``."""
        data = self.model_dump()
        for key, value in sections.items():
            if isinstance(value, dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return ExperimentConfig.model_validate(data)


def _describe(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "(top level)"
    return f"{source}: {where}: {first['msg']}"


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment TOML file; errors name the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise AmpcError(f"config file {path} does not exist")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise AmpcError(f"{path} is not valid TOML: {exc}") from None
    return parse_config(raw, source=str(path))


def parse_config(raw: dict, *, source: str = "config") -> ExperimentConfig:
    try:
        return ExperimentConfig.model_validate(raw)
    except ValidationError as err:
        raise AmpcError(_describe(err, source)) from None
