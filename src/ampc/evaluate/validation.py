"""Statistical validation of a closed loop from random initial states (Hertneck et al. 2018).

The closed loop (a policy, the policy with the MPC as fallback, or the MPC itself) is simulated
for the evaluation's number of steps from ``N`` independent initial states drawn uniformly from a
region, and each episode is judged by the evaluator's own success criterion
(:func:`ampc.evaluate.metrics.episode_success`).  With ``k`` successes, ``p_hat = k / N`` and
``delta = 1 - confidence``:

* Hoeffding's inequality gives, with probability at least ``1 - delta`` over the draw of the
  samples, ``p >= p_hat - sqrt(ln(1 / delta) / (2 N))`` (:func:`hoeffding_lower_bound`), where
  ``p`` is the probability that an initial state drawn from the same distribution leads to a
  successful episode.  For the bound to be at most ``margin`` below ``p_hat``,
  ``N >= ln(1 / delta) / (2 margin^2)`` samples are needed (:func:`samples_needed`).
* The exact one-sided Clopper-Pearson bound ``Beta^{-1}(delta; k, N - k + 1)`` (0 for ``k = 0``)
  holds at the same confidence and is never looser (:func:`clopper_pearson_lower_bound`).

What this does and does not say.  The bound is about the simulated closed loop (the plant model,
or ``simulator`` for a mismatch) from the sampling distribution (uniform in the region), for the
given number of steps; it says nothing about states outside the region, another distribution, or
the real plant.  It requires the samples to be independent of the policy: they come from a random
stream (:data:`VALIDATION_STREAM`) that no learner or evaluation draws from, so the same seed
does not reproduce a training or evaluation state.  It is a statement about a rate, not a
guarantee for any one initial state: the failing states found are written out to be examined.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence, Union

import numpy as np

from ampc.data.sampling import REGIONS, sample_initial_states
from ampc.errors import AmpcError
from ampc.evaluate.config import EvaluationConfig
from ampc.evaluate.evaluator import MPC, episode_costs, episode_penalties, fallback_labeller, path_violations
from ampc.evaluate.holdable import DEFAULT_HORIZON, DEFAULT_RANDOM_GUESSES, check_starts
from ampc.evaluate.metrics import json_ready, steps_outside_box, summary, target_half_widths
from ampc.parallel import Executor, make_executor
from ampc.plants import Plant
from ampc.progress import progress_bar
from ampc.safety import SafetyConfig, SafetyMonitor, monitored_rollout
from ampc.success import FAILURE_REASONS, Outcomes, failure_reasons, judge_episodes  # noqa: F401  (re-exported)
from ampc.sim import Rollout, teacher_rollout_task, rollout, teacher_parameters
from ampc.teacher import Teacher, cached_teacher, lqr_gain

#: Second entry of the seed sequence ``[seed, VALIDATION_STREAM + region index]`` of the initial
#: states ("vali" in ASCII): learners and evaluations draw from ``[seed]`` and ``[seed, small i]``.
VALIDATION_STREAM = 0x76616C69

Controller = Union[Callable[[np.ndarray], np.ndarray], str]
#: Every episode of a validation, one row each (:meth:`Validation.episodes_table`).
EPISODES_FILE = "episodes.parquet"


# ---------------------------------------------------------------------- the bounds
def check_confidence(confidence: float) -> float:
    """``1 - confidence`` (the bounds' delta); one line unless 0 < confidence < 1."""
    if not (isinstance(confidence, (int, float)) and 0.0 < confidence < 1.0):
        raise AmpcError(f"confidence must lie strictly between 0 and 1 (e.g. 0.99), got {confidence}")
    return 1.0 - float(confidence)


def _counts(successes: int, samples: int) -> None:
    if samples < 1:
        raise AmpcError(f"samples must be at least 1, got {samples}")
    if not 0 <= successes <= samples:
        raise AmpcError(f"successes must lie between 0 and samples ({samples}), got {successes}")


def hoeffding_lower_bound(successes: int, samples: int, confidence: float) -> float:
    """One-sided Hoeffding lower bound on the success probability.

    :param successes: successful episodes ``k``.
    :param samples: episodes ``N`` (independent initial states).
    :param confidence: ``1 - delta``, in (0, 1).
    :returns: ``k / N - sqrt(ln(1 / delta) / (2 N))``, clipped at 0 (a negative bound says
        nothing more than 0).
    """
    _counts(successes, samples)
    delta = check_confidence(confidence)
    return max(0.0, successes / samples - math.sqrt(math.log(1.0 / delta) / (2.0 * samples)))


def clopper_pearson_lower_bound(successes: int, samples: int, confidence: float) -> float:
    """Exact one-sided Clopper-Pearson lower bound on the success probability.

    :param successes: successful episodes ``k``.
    :param samples: episodes ``N``.
    :param confidence: ``1 - delta``, in (0, 1).
    :returns: ``scipy.stats.beta.ppf(delta, k, N - k + 1)``, and 0 for ``k = 0``.
    """
    from scipy.stats import beta

    _counts(successes, samples)
    delta = check_confidence(confidence)
    if successes == 0:
        return 0.0
    return float(beta.ppf(delta, successes, samples - successes + 1))


def samples_needed(margin: float, confidence: float) -> int:
    """Samples for the Hoeffding bound to lie at most ``margin`` below the observed rate.

    :param margin: the gap ``sqrt(ln(1 / delta) / (2 N))`` to reach, in (0, 1).
    :param confidence: ``1 - delta``, in (0, 1).
    :returns: the least ``N`` with ``N >= ln(1 / delta) / (2 margin^2)``.
    """
    delta = check_confidence(confidence)
    if not (isinstance(margin, (int, float)) and 0.0 < margin < 1.0):
        raise AmpcError(f"margin must lie strictly between 0 and 1 (e.g. 0.01), got {margin}")
    return math.ceil(math.log(1.0 / delta) / (2.0 * margin**2) - 1e-9)


# ---------------------------------------------------------------------- episodes
def validation_states(plant: Plant, samples: int, region: str, seed: int, *, outer_scale: float = 1.5) -> np.ndarray:
    """``samples`` independent initial states of ``region`` from the validation stream.

    Drawn by :func:`ampc.data.sampling.sample_initial_states` with
    ``np.random.default_rng([seed, VALIDATION_STREAM + region index])``; a larger ``samples``
    extends, not reshuffles, the states of a smaller one.
    """
    if region not in REGIONS:
        raise AmpcError(f"unknown region {region!r}: use inside or outside")
    if samples < 1:
        raise AmpcError(f"samples must be at least 1, got {samples}")
    rng = np.random.default_rng([int(seed), VALIDATION_STREAM + REGIONS.index(region)])
    return sample_initial_states(plant, samples, region, rng, outer_scale=outer_scale)


def validation_parameters(parameters: Sequence, samples: int, region: str, seed: int) -> np.ndarray:
    """``(samples, np)`` parameters of the validation's episodes, uniform in their ranges, from
    ``np.random.default_rng([seed, VALIDATION_STREAM + region index, PARAMETER_STREAM])`` (a stream
    beside the initial states', so the states are those of a validation without parameters)."""
    from ampc.evaluate.parameters import PARAMETER_STREAM, draw_parameters

    rng = np.random.default_rng([int(seed), VALIDATION_STREAM + REGIONS.index(region), PARAMETER_STREAM])
    return draw_parameters(parameters, samples, rng)


@dataclass(frozen=True)
class Validation:
    """The outcome of :func:`validate`; the bounds are derived from the counts.

    :ivar plant: the plant's name.
    :ivar region: ``inside`` or ``outside``.
    :ivar seed: seed of the initial states.
    :ivar steps: control steps per episode.
    :ivar confidence: ``1 - delta`` of the bounds.
    :ivar margin: the margin of :attr:`samples_needed`.
    :ivar initial_states: ``(N, nx)``.
    :ivar success: ``(N,)`` per episode.
    :ivar reasons: ``(N,)`` failure reason (``""`` where it succeeded), see
        :func:`ampc.success.judge_episodes`.
    :ivar final_states: ``(N, nx)`` the state after the last step.
    :ivar fallback_steps: ``(N,)`` steps at which the MPC acted, with a safety monitor; else ``None``.
    :ivar fallback: the monitor's summary (``fallback_rate``, ``episodes_with_fallback``, ...) and
        settings, or ``None``.
    :ivar mpc_label_failures: MPC solves that did not converge (of the MPC's episodes, or of the
        fallback), or ``None`` for a policy alone.
    :ivar seconds: wall-clock time of the closed loops.
    :ivar holdable: ``(N,)`` whether some control sequence holds the start in 1.05 x B (True where
        the episode succeeded; :mod:`ampc.evaluate.holdable` for the failing ones), or ``None``
        where not checked (outside starts, or ``holdable_horizon=0``).
    :ivar excursion: ``(N,)`` the excursion found from each failing start (NaN elsewhere), or ``None``.
    :ivar params: ``(N, np)`` each episode's parameters (an OCP that declares some), or ``None``.
    :ivar parameters: the declared :class:`ampc.ocp.Parameter` objects (names and ranges of ``params``).
    :ivar parameter_bins: bins of each range in ``by_parameter`` (3: thirds).
    :ivar left_step: ``(N,)`` the step at which a ``left_envelope`` episode left 1.05 x B (-1 for
        the others), or ``None``.
    :ivar cost: ``(N,)`` each episode's closed-loop cost ``sum_t l(x_t, u_t, p)``
        (:func:`ampc.evaluate.evaluator.episode_costs`), or ``None``.
    :ivar outside_box_steps: ``(N,)`` steps outside B after the episode first entered it
        (:func:`ampc.evaluate.metrics.steps_outside_box`), or ``None``.
    :ivar path_steps: ``(N,)`` steps violating one of the OCP's path constraints
        (:func:`ampc.evaluate.evaluator.path_violations`; -1 where not finite), or ``None`` (no
        path constraint).
    :ivar path_largest: ``(N,)`` each episode's largest path-constraint violation, or ``None``.
    :ivar penalty: ``(N,)`` each episode's soft-constraint penalty as the OCP prices it
        (:func:`ampc.evaluate.evaluator.episode_penalties`; ``cost + penalty`` is the OCP's
        objective over the episode), or ``None`` (no soft constraint).
    """

    plant: str
    region: str
    seed: int
    steps: int
    confidence: float
    margin: float
    initial_states: np.ndarray
    success: np.ndarray
    reasons: np.ndarray
    final_states: np.ndarray
    fallback_steps: np.ndarray | None
    fallback: dict | None
    mpc_label_failures: int | None
    seconds: float
    holdable: np.ndarray | None = None
    excursion: np.ndarray | None = None
    params: np.ndarray | None = None
    parameters: tuple = ()
    parameter_bins: int = 3
    left_step: np.ndarray | None = None
    cost: np.ndarray | None = None
    outside_box_steps: np.ndarray | None = None
    path_steps: np.ndarray | None = None
    path_largest: np.ndarray | None = None
    penalty: np.ndarray | None = None

    @property
    def samples(self) -> int:
        return int(len(self.success))

    @property
    def successes(self) -> int:
        return int(np.sum(self.success))

    @property
    def success_rate(self) -> float:
        return self.successes / self.samples

    @property
    def hoeffding_lower_bound(self) -> float:
        return hoeffding_lower_bound(self.successes, self.samples, self.confidence)

    @property
    def clopper_pearson_lower_bound(self) -> float:
        return clopper_pearson_lower_bound(self.successes, self.samples, self.confidence)

    @property
    def samples_needed(self) -> int:
        return samples_needed(self.margin, self.confidence)

    def failures_by_reason(self) -> dict[str, int]:
        """Failing episodes per reason of :data:`FAILURE_REASONS`."""
        return {r: int(np.sum(self.reasons == r)) for r in FAILURE_REASONS}

    def to_dict(self) -> dict:
        """The numbers of ``validation.json`` (without the caller's provenance)."""
        return json_ready({
            "samples": self.samples, "successes": self.successes, "success_rate": self.success_rate,
            "confidence": self.confidence, "delta": 1.0 - self.confidence,
            "hoeffding_lower_bound": self.hoeffding_lower_bound,
            "clopper_pearson_lower_bound": self.clopper_pearson_lower_bound,
            "margin": self.margin, "samples_needed": self.samples_needed,
            "hoeffding_margin": math.sqrt(math.log(1.0 / (1.0 - self.confidence)) / (2.0 * self.samples)),
            "region": self.region, "seed": self.seed, "steps": self.steps, "plant": self.plant,
            "failures": self.failures_by_reason(), "left_envelope_step": self._left_steps(),
            "fallback": self.fallback,
            "mpc_label_failures": self.mpc_label_failures, "seconds": round(self.seconds, 2),
            **self._holdable_dict(), **self._closed_loop_dict(),
            **({} if self.params is None else {"parameters": {
                "names": [p.name for p in self.parameters], "units": [p.unit for p in self.parameters],
                "ranges": [[p.low, p.high] for p in self.parameters]}, "by_parameter": self.by_parameter()}),
        })

    def by_parameter(self) -> dict:
        """Per parameter, per bin of its range (thirds by default): ``samples``, ``successes``,
        ``success_rate`` and, where checked, ``holdable`` and ``success_rate_holdable`` -- so that
        the policy's rates can be set against the MPC's validation on the same seed bin by bin."""
        from ampc.evaluate.parameters import bin_edges, bin_index

        out: dict = {}
        if self.params is None:
            return out
        ok = np.asarray(self.success, dtype=bool)
        held = None if self.holdable is None else np.asarray(self.holdable, dtype=bool)
        for j, par in enumerate(self.parameters):
            edges = bin_edges(par, self.parameter_bins)
            idx = bin_index(self.params[:, j], edges)
            rows = []
            for b in range(self.parameter_bins):
                m = idx == b
                row = {"bin": b, "low": float(edges[b]), "high": float(edges[b + 1]), "samples": int(m.sum()),
                       "successes": int(ok[m].sum()), "success_rate": float(np.mean(ok[m])) if m.any() else None}
                if held is not None:
                    h = m & held
                    row["holdable"] = int(h.sum())
                    row["success_rate_holdable"] = float(np.mean(ok[h])) if h.any() else None
                rows.append(row)
            out[par.name] = {"edges": edges.tolist(), "unit": par.unit, "bins": rows}
        return out

    def _left_steps(self) -> dict:
        """``min`` / ``median`` / ``max`` step at which the ``left_envelope`` episodes left."""
        left = np.full(self.samples, -1) if self.left_step is None else np.asarray(self.left_step)
        return Outcomes(np.asarray(self.success, dtype=bool), np.asarray(self.reasons), left).left_steps()

    def _closed_loop_dict(self) -> dict:
        """``closed_loop_cost`` (median, p95, mean and sum over the finite episodes, and how many are
        not finite) and ``constraint_violations`` (episodes and steps outside B after entering it;
        with path constraints, episodes and steps violating one and the largest violation)."""
        out: dict = {}
        if self.cost is not None:
            c = np.asarray(self.cost, dtype=float)
            ok = np.isfinite(c)
            out["closed_loop_cost"] = {**summary(c[ok]), "mean": float(np.mean(c[ok])) if ok.any() else None,
                                       "sum": float(np.sum(c[ok])), "non_finite": int(np.sum(~ok))}
            if self.penalty is not None:
                pen = np.asarray(self.penalty, dtype=float)
                ok = ok & np.isfinite(pen)
                out["closed_loop_cost"]["penalty_sum"] = float(np.sum(pen[ok]))
                out["closed_loop_cost"]["with_penalty"] = {**summary((c + pen)[ok]), "sum": float(np.sum((c + pen)[ok]))}
        v: dict = {}
        if self.outside_box_steps is not None:
            b = np.asarray(self.outside_box_steps)
            v.update(episodes_outside_box=int(np.sum(b > 0)), steps_outside_box=int(np.sum(b)))
        if self.path_steps is not None:
            ps = np.asarray(self.path_steps)
            largest = np.asarray(self.path_largest, dtype=float)
            v.update(episodes_violating_path=int(np.sum(ps > 0)), steps_violating_path=int(np.sum(ps[ps > 0])),
                     largest_path_violation=float(np.nanmax(largest)) if np.isfinite(largest).any() else None)
        if v:
            out["constraint_violations"] = v
        return out

    def episodes_table(self):
        """Every episode as an Arrow table (``episodes.parquet``): ``episode``, ``success``,
        ``reason`` (empty where it succeeded) and, where recorded, ``cost``, ``penalty``, ``steps_outside_box``,
        ``path_violation_steps`` and ``path_violation_largest`` -- what a paired comparison of two
        validations on the same starts reads (:func:`compare_validations`)."""
        import pyarrow as pa

        cols = {"episode": pa.array(np.arange(self.samples), type=pa.int64()),
                "success": pa.array(np.asarray(self.success, dtype=bool), type=pa.bool_()),
                "reason": pa.array([str(r) for r in self.reasons], type=pa.string())}
        for name, values, kind in (("cost", self.cost, pa.float64()), ("penalty", self.penalty, pa.float64()),
                                   ("steps_outside_box", self.outside_box_steps, pa.int64()),
                                   ("path_violation_steps", self.path_steps, pa.int64()),
                                   ("path_violation_largest", self.path_largest, pa.float64())):
            if values is not None:
                cols[name] = pa.array(np.asarray(values), type=kind)
        return pa.table(cols)

    def _holdable_dict(self) -> dict:
        if self.holdable is None:
            return {"unholdable": None, "success_upper_bound": None, "success_rate_holdable": None}
        held = np.asarray(self.holdable, dtype=bool)
        return {"unholdable": int(np.sum(~held)), "success_upper_bound": float(np.mean(held)),
                "success_rate_holdable": float(np.sum(self.success & held) / held.sum()) if held.any() else None}

    def failing_table(self, state_names: Sequence[str]):
        """The failing episodes as an Arrow table: ``episode``, the initial state, ``reason``,
        ``left_step`` (the step at which a ``left_envelope`` episode left 1.05 x B; null for the
        other reasons), ``final_<state>`` and, with a monitor, ``fallback_steps``."""
        import pyarrow as pa

        bad = np.flatnonzero(~np.asarray(self.success, dtype=bool))
        cols = {"episode": pa.array(bad, type=pa.int64())}
        for j, name in enumerate(state_names):
            cols[name] = pa.array(self.initial_states[bad, j], type=pa.float64())
        cols["reason"] = pa.array([str(r) for r in self.reasons[bad]], type=pa.string())
        if self.left_step is not None:
            steps = np.asarray(self.left_step)[bad]
            cols["left_step"] = pa.array(steps, type=pa.int64(), mask=steps < 0)
        for j, name in enumerate(state_names):
            cols[f"final_{name}"] = pa.array(self.final_states[bad, j], type=pa.float64())
        if self.fallback_steps is not None:
            cols["fallback_steps"] = pa.array(self.fallback_steps[bad], type=pa.int64())
        if self.holdable is not None:
            cols["holdable"] = pa.array(np.asarray(self.holdable, dtype=bool)[bad], type=pa.bool_())
            cols["excursion"] = pa.array(np.asarray(self.excursion, dtype=float)[bad], type=pa.float64())
        return pa.table(cols)


def validate(
    controller: Controller,
    teacher: Teacher,
    *,
    samples: int,
    confidence: float = 0.99,
    region: str = "inside",
    seed: int = 0,
    steps: int = EvaluationConfig.steps,
    margin: float = 0.01,
    safety: SafetyConfig | None = None,
    executor: Executor | None = None,
    outer_scale: float = 1.5,
    target_set: Sequence[float] | None = None,
    simulator: Plant | None = None,
    chunk_episodes: int | None = None,
    progress: bool = False,
    holdable_horizon: int = DEFAULT_HORIZON,
    holdable_random_guesses: int = DEFAULT_RANDOM_GUESSES,
    controller_parameters: bool = False,
    parameter_bins: int = 3,
) -> Validation:
    """Simulate ``samples`` closed-loop episodes from independent initial states and count successes.

    :param controller: a batch policy ``(n, nx) -> (n, nu)``, or ``"mpc"`` for the teacher itself.
    :param teacher: the MPC (the fallback, or the controller for ``"mpc"``); its plant is the
        simulated one unless ``simulator``.
    :param samples: number of episodes ``N`` (at least 1).
    :param confidence: ``1 - delta`` of the bounds, in (0, 1).
    :param region: where the initial states are drawn (``inside`` or ``outside``).
    :param seed: seed of the initial states (see :func:`validation_states`).
    :param steps: control steps per episode (the evaluation's default).
    :param margin: the margin for :attr:`Validation.samples_needed`.
    :param safety: run the policy under a :class:`~ampc.safety.SafetyMonitor` with these settings.
    :param executor: runs MPC solves (episodes of the MPC, fallback solves); default one process
        per core, closed after.
    :param outer_scale: size of the outer box of ``outside`` starts, relative to B.
    :param target_set: target half-widths (default the plant's).
    :param simulator: the simulated plant, for a model mismatch.
    :param chunk_episodes: episodes simulated together (the unit of progress); default 500 for a
        policy and enough chunks to keep every worker busy for the MPC.
    :param progress: show a Rich progress bar.
    :param holdable_horizon: for ``inside`` starts, check from each failing start whether any
        control sequence holds it in 1.05 x B over this many steps (:mod:`ampc.evaluate.holdable`):
        the starts that none holds bound the success rate of every controller; 0 skips the check.
    :param holdable_random_guesses: random control sequences that start that check.
    :param controller_parameters: the controller takes the OCP's parameters,
        ``controller(states, params)`` (a parametric policy).  Where the teacher's OCP declares
        parameters each episode draws its own (:func:`validation_parameters`), simulated with them
        and judged around ``OCP.target_centre(p)``; ``by_parameter`` splits the results.
    :param parameter_bins: bins of each parameter's range in ``by_parameter``.
    """
    is_mpc = isinstance(controller, str)
    if is_mpc and controller != MPC:
        raise AmpcError(f"unknown controller {controller!r}: pass a policy or 'mpc'")
    if is_mpc and safety is not None:
        raise AmpcError("the MPC fallback wraps a policy; the MPC itself needs none (drop --fallback)")
    check_confidence(confidence)
    samples_needed(margin, confidence)
    if steps < 1:
        raise AmpcError(f"steps must be at least 1, got {steps}")
    if chunk_episodes is not None and chunk_episodes < 1:
        raise AmpcError(f"chunk_episodes must be at least 1, got {chunk_episodes}")
    teacher = cached_teacher(teacher)
    plant = teacher.plant
    x0 = validation_states(plant, samples, region, seed, outer_scale=outer_scale)
    declared = teacher_parameters(teacher)
    if controller_parameters and not declared:
        raise AmpcError("the controller takes parameters but the teacher's OCP declares none")
    names = [p.name for p in declared]
    params = validation_parameters(declared, samples, region, seed) if declared else None
    centre_all = None if params is None else teacher.ocp.target_centre(params)
    target = target_half_widths(plant, target_set)
    own = executor is None
    executor = executor or make_executor()
    act_with_parameters = controller  # with parameters it is called (x, p); a state-only one ignores p
    if declared and not controller_parameters and not is_mpc:
        act_with_parameters = lambda x, _p, f=controller: f(x)  # type: ignore[misc,operator]  # noqa: E731
    monitor = None if safety is None else SafetyMonitor(
        policy=act_with_parameters, teacher=teacher, config=safety, label=fallback_labeller(teacher, executor))
    size = chunk_episodes or (max(1, min(50, -(-samples // (4 * max(1, executor.workers))))) if is_mpc else 500)
    parts = [slice(i, min(i + size, samples)) for i in range(0, samples, size)]
    success = np.zeros(samples, dtype=bool)
    reasons = np.full(samples, "", dtype=object)
    left_step = np.full(samples, -1, dtype=np.int64)
    final = np.empty((samples, plant.nx))
    cost = np.full(samples, np.nan)
    outside = np.zeros(samples, dtype=np.int64)
    ocp = getattr(teacher, "ocp", None)
    has_path = ocp is not None and bool(ocp.constraints)
    has_soft = ocp is not None and (ocp.state_bounds == "soft" or any(c.soft for c in ocp.constraints))
    penalty = np.full(samples, np.nan) if has_soft else None
    path_steps = np.zeros(samples, dtype=np.int64) if has_path else None
    path_largest = np.zeros(samples) if has_path else None
    fb_steps = None if monitor is None else np.zeros(samples, dtype=np.int64)
    fb_reasons, label_failures = {}, 0
    check = holdable_horizon > 0 and bool(np.all(plant.in_box(x0)))
    holdable = np.ones(samples, dtype=bool) if check else None
    excursion = np.full(samples, np.nan) if check else None
    sim = simulator or plant

    def record(s: slice, ro: Rollout) -> None:
        centre = None if centre_all is None else centre_all[s]
        judged = judge_episodes(plant, ro.states, target, centre=centre)
        success[s], reasons[s], left_step[s] = judged.success, judged.reasons, judged.left_step
        final[s] = ro.states[:, -1]
        p_s = None if params is None else params[s]
        cost[s] = episode_costs(teacher, ro.states, ro.controls, p_s)
        if penalty is not None:
            penalty[s] = episode_penalties(teacher, ro.states, ro.controls, p_s)
        outside[s] = steps_outside_box(plant, ro.states)
        if has_path:
            found_path = path_violations(teacher, ro.states, ro.controls, p_s)
            path_steps[s], path_largest[s] = found_path["steps"], found_path["largest"]  # type: ignore[index]
        if check:
            settings = dict(gain=lqr_gain(teacher), horizon=holdable_horizon, random_guesses=holdable_random_guesses,
                            seed=seed, executor=executor)
            if params is None:
                found = check_starts(sim, ro.states, ro.controls, success[s], **settings)
            else:  # each failing start with its own plant parameters
                from ampc.evaluate.parameters import check_starts_per_parameters

                in_sim = [i for i, n in enumerate(names) if n in sim.params]
                found = check_starts_per_parameters(sim, ro.states, ro.controls, success[s], params[s][:, in_sim],
                                                    [names[i] for i in in_sim], **settings)
            holdable[s] = found["holdable"]
            idx = np.arange(s.start, s.stop)[found["checked"]]
            excursion[idx] = found["excursion"]

    started = time.perf_counter()
    try:
        with progress_bar(progress, f"validate {'mpc' if is_mpc else 'policy'} ({region})", samples) as advance:
            if is_mpc:
                tasks = [(teacher, x0[s], steps, simulator) + (() if params is None else (params[s],)) for s in parts]
                for i, ro in executor.run(teacher_rollout_task, tasks):
                    record(parts[i], ro)
                    label_failures += int(np.sum(~ro.labels.success))
                    advance(parts[i].stop - parts[i].start)
            else:
                for s in parts:
                    if monitor is None and params is not None:
                        ro = rollout(act_with_parameters, plant, x0[s], steps, simulator=simulator, params=params[s],
                                     parameter_names=names)
                    elif monitor is None:
                        ro = rollout(controller, plant, x0[s], steps, simulator=simulator)
                    else:
                        run = monitored_rollout(monitor, x0[s], steps, simulator=simulator,
                                                params=None if params is None else params[s])
                        ro = run.rollout
                        fb_steps[s] = run.fallback.sum(axis=1)
                        for r, m in run.reasons.items():
                            fb_reasons[r] = fb_reasons.get(r, 0) + int(m.sum())
                        label_failures += run.mpc_failures
                    record(s, ro)
                    advance(s.stop - s.start)
    finally:
        if own:
            executor.close()
    seconds = time.perf_counter() - started
    fallback = None
    if monitor is not None:
        total = samples * steps
        fallback = {"fallback_rate": float(fb_steps.sum()) / total,
                    "episodes_with_fallback": int(np.sum(fb_steps > 0)),
                    "fallback_reasons": {r: n / total for r, n in fb_reasons.items()},
                    "safety": safety.to_dict()}
    return Validation(plant=plant.name, region=region, seed=int(seed), steps=int(steps),
                      confidence=float(confidence), margin=float(margin), initial_states=x0, success=success,
                      reasons=reasons, final_states=final, fallback_steps=fb_steps, fallback=fallback,
                      mpc_label_failures=label_failures if is_mpc or monitor is not None else None, seconds=seconds,
                      holdable=holdable, excursion=excursion, params=params, parameters=declared,
                      parameter_bins=parameter_bins, left_step=left_step, cost=cost, outside_box_steps=outside,
                      path_steps=path_steps, path_largest=path_largest, penalty=penalty)


# ---------------------------------------------------------------------- files
def validation_tables(result: dict, failing: list[list[object]], state_names: Sequence[str]) -> list:
    """The report's tables of one ``validation.json`` dict and the first failing episodes."""
    tables = [
        ("Closed-loop success from independent initial states (the success criterion of docs/definitions.md)",
         ["region", "samples", "successes", "success rate", "confidence", "Hoeffding lower bound",
          "Clopper-Pearson lower bound"],
         [[result["region"], result["samples"], result["successes"], result["success_rate"], result["confidence"],
           result["hoeffding_lower_bound"], result["clopper_pearson_lower_bound"]]]),
        (f"Samples for a Hoeffding margin of {result['margin']:g} at this confidence",
         ["margin", "samples needed", "samples run", "margin reached"],
         [[result["margin"], result["samples_needed"], result["samples"], result["hoeffding_margin"]]]),
        ("Failing episodes by reason (the first that applies; docs/definitions.md#failure-reasons)",
         ["reason", "episodes"], [[r, n] for r, n in result["failures"].items()]),
    ]
    if result.get("success_upper_bound") is not None:
        tables.insert(1, ("Starts that no controller can hold in 1.05 x B (minimum-excursion check of each "
                          "failing start): every controller's success rate is at most the upper bound",
                          ["unholdable starts", "success upper bound", "success rate on holdable starts"],
                          [[result["unholdable"], result["success_upper_bound"], result["success_rate_holdable"]]]))
    for name, entry in (result.get("by_parameter") or {}).items():
        tables.insert(1, (f"Success per bin of the range of {name} (set against the MPC's validation on the same "
                          "seed: the same starts and parameters)",
                          ["bin", "samples", "successes", "success rate", "holdable starts",
                           "success rate on holdable starts"],
                          [[f"[{b['low']:.4g}, {b['high']:.4g}]", b["samples"], b["successes"], b["success_rate"],
                            b.get("holdable"), b.get("success_rate_holdable")] for b in entry["bins"]]))
    cost, viol = result.get("closed_loop_cost"), result.get("constraint_violations") or {}
    if cost:
        tables.append(("Closed-loop cost sum_t l(x_t, u_t) per episode, and the constraints",
                       ["median", "p95", "sum", "non-finite episodes", *viol],
                       [[cost["median"], cost["p95"], cost["sum"], cost["non_finite"], *viol.values()]]))
    cmp = result.get("comparison")
    if cmp:
        ratio = cmp.get("cost_ratio") or {}
        both = ratio.get("both_succeed") or {}
        tables.append((f"Paired start by start with {cmp['against']} (the same starts)",
                       ["starts lost", "starts gained", "cost ratio median", "p95", "ratio of the sums",
                        "median where both succeed", "ratio of the sums where both succeed"],
                       [[cmp["lost"], cmp["gained"], ratio.get("median"), ratio.get("p95"), ratio.get("sum"),
                         both.get("median"), both.get("sum")]]))
    fb = result.get("fallback")
    if fb:
        tables.append(("Policy with the MPC as fallback (safety monitor)",
                       ["fallback rate (steps)", "episodes with fallback", "MPC label failures"]
                       + [f"failed {r}" for r in fb["fallback_reasons"]],
                       [[fb["fallback_rate"], fb["episodes_with_fallback"], result["mpc_label_failures"]]
                        + list(fb["fallback_reasons"].values())]))
    if failing:
        tables.append((f"First {len(failing)} failing initial states (all in failing_states.parquet)",
                       ["episode", *state_names, "reason", "left 1.05 x B at step"]
                       + (["holdable", "excursion"] if len(failing[0]) > len(state_names) + 3 else []),
                       failing))
    return tables


def write_validation(validation: Validation, out: str | Path, *, state_names: Sequence[str], provenance: dict,
                     config_toml_text: str, title: str) -> dict:
    """Write ``validation.json``, ``failing_states.parquet``, ``episodes.parquet`` and ``report.html`` into ``out``.

    :param validation: the result of :func:`validate`.
    :param out: the directory (created if needed).
    :param state_names: the plant's state names (column names).
    :param provenance: merged into ``validation.json`` (e.g. ``policy`` path and sha256, ``mpc``).
    :param config_toml_text: the configuration shown in the report.
    :param title: the report's title.
    :returns: the ``validation.json`` dict.
    """
    from ampc.files import atomic_write_text
    from ampc.evaluate.report import write_report
    from ampc.statesio import write_parquet

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = {**validation.to_dict(), **json_ready(provenance)}
    atomic_write_text(out / "validation.json", json.dumps(result, indent=2))
    table = validation.failing_table(state_names)
    write_parquet(table, out / "failing_states.parquet")
    write_parquet(validation.episodes_table(), out / EPISODES_FILE)
    first = table.slice(0, 20).to_pylist()
    failing = [[row["episode"], *(row[n] for n in state_names), row["reason"], row.get("left_step")]
               + ([row["holdable"], row["excursion"]] if "holdable" in row else []) for row in first]
    bound = result["hoeffding_lower_bound"]
    held = ""
    if result.get("success_upper_bound") is not None:
        held = (" Of the failing starts, {u} cannot be held in 1.05 x the box by any control sequence found "
                "(minimum-excursion check), so no controller exceeds a success rate of {ub:.4g} on these "
                "starts; on the others this controller succeeds at {sh:.4g}.").format(
                    u=result["unholdable"], ub=result["success_upper_bound"], sh=result["success_rate_holdable"])
    note = ("<p>With confidence {c:g}, the probability that an initial state drawn uniformly from the "
            "<b>{r}</b> region leads to a successful episode of {t} steps is at least {b:.4g} (Hoeffding; "
            "Clopper-Pearson: {cp:.4g}). The bound concerns the simulated closed loop and this sampling "
            "distribution only.{h}</p>").format(c=result["confidence"], r=result["region"], t=result["steps"],
                                                b=bound, cp=result["clopper_pearson_lower_bound"], h=held)
    write_report(out, title=title, config_toml_text=config_toml_text,
                 metrics=validation_tables(result, failing, state_names), figures=[], extra_html=note)
    return result


# ---------------------------------------------------------------------- paired comparison
#: What two validations must share for their starts to be the same.
SAME_STARTS = ("plant", "region", "seed", "samples", "steps")


def read_validation(folder: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``validation.json`` and the columns of ``episodes.parquet`` of a validation folder, checked
    (every episode present, in order)."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    path = folder / "validation.json"
    if not path.is_file():
        raise AmpcError(f"{folder} holds no validation.json: give the --out folder of an `ampc validate` run")
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise AmpcError(f"{path} is not readable JSON ({exc}): validate again") from None
    episodes = folder / EPISODES_FILE
    if not episodes.is_file():
        raise AmpcError(f"{folder} has no {EPISODES_FILE} (validated by an older ampc): validate it again")
    try:
        table = pq.read_table(episodes)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise AmpcError(f"{episodes} is not a readable Parquet file ({exc}): validate again") from None
    cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    n = result.get("samples")
    if ("episode" not in cols or "success" not in cols or len(cols["episode"]) != n
            or not np.array_equal(cols["episode"], np.arange(n))
            or int(np.sum(cols["success"])) != result.get("successes")):
        raise AmpcError(f"{episodes} does not match {path} (episodes missing or out of order): validate again")
    return result, cols


def compare_validations(result: dict, episodes: dict[str, np.ndarray], reference: dict,
                        reference_episodes: dict[str, np.ndarray]) -> dict:
    """A controller's validation paired start by start with another's (the MPC's) on the same starts.

    :returns: ``lost`` (starts it fails where the reference succeeds) and ``gained`` (the reverse);
        ``cost_ratio``: the per-start ratio of closed-loop costs, ``median`` and ``p95``, and
        ``sum``, the ratio of the summed costs -- over the starts where both costs are finite
        (``starts``), and again over the starts both succeed on (``both_succeed``); and both
        validations' ``constraint_violations``.
    :raises AmpcError: when the validations were not made on the same starts.
    """
    differ = [k for k in SAME_STARTS if result.get(k) != reference.get(k)]
    if differ:
        raise AmpcError(f"the two validations differ in {', '.join(differ)}: not the same starts; validate both "
                        "with the same --samples, --region, --seed and --steps")
    ok, ref_ok = episodes["success"].astype(bool), reference_episodes["success"].astype(bool)
    out: dict = {"samples": int(len(ok)), "lost": int(np.sum(~ok & ref_ok)), "gained": int(np.sum(ok & ~ref_ok))}
    if "cost" in episodes and "cost" in reference_episodes:
        c, r = episodes["cost"].astype(float), reference_episodes["cost"].astype(float)
        finite = np.isfinite(c) & np.isfinite(r) & (r > 0)

        def ratios(mask: np.ndarray) -> dict:
            if not mask.any():
                return {"starts": 0, "median": None, "p95": None, "sum": None}
            return {"starts": int(mask.sum()), **summary(c[mask] / r[mask]),
                    "sum": float(np.sum(c[mask]) / np.sum(r[mask]))}

        out["cost_ratio"] = {**ratios(finite), "both_succeed": ratios(finite & ok & ref_ok)}
        if "penalty" in episodes and "penalty" in reference_episodes:  # the OCP's objective: cost + soft penalties
            c, r = c + episodes["penalty"].astype(float), r + reference_episodes["penalty"].astype(float)
            finite = np.isfinite(c) & np.isfinite(r) & (r > 0)
            out["cost_with_penalty_ratio"] = {**ratios(finite), "both_succeed": ratios(finite & ok & ref_ok)}
    out["constraint_violations"] = {"this": result.get("constraint_violations"),
                                    "reference": reference.get("constraint_violations")}
    return json_ready(out)  # type: ignore[return-value]
