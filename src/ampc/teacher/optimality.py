"""Label optimality: is a label's local minimum the cheapest one that more starts find?

The MPC's OCP is non-convex; the teacher solves it from its configured guesses only
(:attr:`ampc.teacher.MPCConfig.guesses`), so a label may be a local minimum with a cheaper one
elsewhere.  :func:`check_optimality` solves each state again from ``K - 1`` more deterministic
guesses -- the *held-state start* (every predicted state held at the state itself, zero
controls: a start no rollout gives, which finds the minimum where the rollouts all leave the box;
without it the check missed 1 of 7 states at K = 4), zero controls and the clipped LQR law (those of
the two the teacher does not use already), then seeded random control sequences, each rolled out
through the model from the state -- and reports per label the best cost found and the label's relative excess over it::

    best_cost   = min(label's cost, the cost of every successful extra solve)
    cost_excess = (cost - best_cost) / max(1, |best_cost|)

Each extra solve is the teacher's main solver from the guess (steps 2-4 of
:mod:`ampc.teacher.mpc`), then IPOPT from the same guess where that fails.  The random sequences
are drawn from ``np.random.default_rng([seed, j])`` for the ``j``-th one, the same for every
state, so the check is a function of the state alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ampc.teacher.base import Labels, TeacherError


@dataclass(frozen=True)
class OptimalityConfig:
    """Settings of the label-optimality check (every default lives here).

    :param guesses: ``K``, the number of starts including the label's own (``K - 1`` extra solves
        per state); 1 checks nothing.
    :param seed: seeds the random control sequences.
    :param excess_threshold: a label counts as having a cheaper local minimum where its
        ``cost_excess`` exceeds this (the reports also give the rate above 5%).
    :param held_start: the first extra start is the held-state start (:data:`HELD`; default
        True); False: the starts of the multi-start teacher with as many (``MultiStartConfig``).
    """

    guesses: int = 4
    seed: int = 0
    excess_threshold: float = 1e-3
    held_start: bool = True

    def __post_init__(self) -> None:
        if self.guesses < 1:
            raise TeacherError(f"--check-optimality needs K >= 1 starts per state, got {self.guesses}")


@dataclass(frozen=True)
class Optimality:
    """The optimality check of a batch of labels.

    :ivar best_cost: ``(n,)`` the lowest cost found (``nan`` where no solve succeeded).
    :ivar cost_excess: ``(n,)`` ``(cost - best_cost) / max(1, |best_cost|)`` (``nan`` where the
        label failed; ``inf`` where only an extra solve succeeded).
    :ivar best_control: ``(n, nu)`` the first control of the cheapest solution.
    """

    best_cost: np.ndarray
    cost_excess: np.ndarray
    best_control: np.ndarray


#: The held-state start: the predicted states all at ``x0``, the controls zero (not a rollout).
HELD = "held"


def extra_guess_names(teacher, k: int, *, held: bool = False) -> list[str]:
    """The names of the ``k - 1`` extra guesses: with ``held`` first :data:`HELD`, then
    ``zero``/``lqr`` not among the teacher's own, then ``random<j>``.  (The multi-start teacher
    asks without ``held``: its labels, and their fingerprint, stay as they were.)"""
    own = tuple(getattr(getattr(teacher, "config", None), "guesses", ()))
    names = ([HELD] if held else []) + [g for g in ("zero", "lqr") if g not in own]
    j = 0
    while len(names) < k - 1:
        names.append(f"random{j}")
        j += 1
    return names[: max(k - 1, 0)]


def guess_controls(teacher, x0: np.ndarray, name: str, seed: int) -> np.ndarray:
    """The control sequence ``(N, nu)`` of guess ``name`` from ``x0`` (LQR: closed loop, clipped)."""
    plant, n = teacher.plant, teacher.ocp.horizon
    if name in ("zero", HELD):
        return np.zeros((n, plant.nu))
    if name == "lqr":
        x, us = np.asarray(x0, dtype=float)[None], []
        for _ in range(n):
            u = np.clip(-x @ teacher.K.T, plant.u_low, plant.u_high)
            us.append(u[0])
            x = plant.step(x, u)
        return np.array(us)
    j = int(name.removeprefix("random"))
    return np.random.default_rng([seed, j]).uniform(plant.u_low, plant.u_high, size=(n, plant.nu))


def _rollout(plant, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    xs = [np.asarray(x0, dtype=float)]
    for u in controls:
        xs.append(plant.step(xs[-1][None], u[None])[0])
    return np.array(xs)


def solve_from_guess(teacher, x0: np.ndarray, controls: np.ndarray, params: np.ndarray | None = None, *,
                     held: bool = False):
    """The teacher's solve from the trajectory of ``controls`` rolled out from ``x0`` (its main
    solver, then IPOPT where that fails); a :class:`ampc.teacher.mpc.Solution`.  ``held``: the
    predicted states all at ``x0`` instead of the rollout (:data:`HELD`)."""
    from ampc.teacher.mpc import Solution

    states = (np.repeat(np.asarray(x0, dtype=float)[None], len(controls) + 1, axis=0) if held
              else _rollout(teacher.plant, x0, controls))
    if not np.all(np.isfinite(states)):
        states = np.repeat(np.asarray(x0, dtype=float)[None], len(controls) + 1, axis=0)
    start = Solution(control=controls[0], success=False, status="guess", iterations=0, solve_time_s=0.0,
                     cost=np.nan, solver="guess", states=states, controls=controls)
    with np.errstate(all="ignore"):
        sol = teacher.resolve_from(x0, start, params=params)
        if not sol.success and teacher.config.solver != "ipopt":
            sol = teacher.resolve_from(x0, start, solver="ipopt", params=params)
    return sol


def check_optimality(teacher, states: np.ndarray, labels: Labels, config: OptimalityConfig | None = None,
                     params: np.ndarray | None = None) -> Optimality:
    """:class:`Optimality` of ``labels`` (the teacher's labels of ``states``)."""
    config = config or OptimalityConfig()
    if not hasattr(teacher, "resolve_from"):
        raise TeacherError("--check-optimality needs ampc's MPC teacher (it solves from more initial guesses); "
                           f"this teacher is a {type(teacher).__name__}")
    states = np.atleast_2d(np.asarray(states, dtype=float))
    names = extra_guess_names(teacher, config.guesses, held=config.held_start)
    cost = np.where(labels.success, labels.cost, np.inf)
    best, best_u = cost.copy(), np.array(labels.controls, dtype=float)
    for i, x in enumerate(states):
        p = None if params is None else params[i]
        for name in names:
            sol = solve_from_guess(teacher, x, guess_controls(teacher, x, name, config.seed), p, held=name == HELD)
            if sol.success and np.isfinite(sol.cost) and sol.cost < best[i]:
                best[i], best_u[i] = sol.cost, sol.control
    with np.errstate(invalid="ignore"):
        excess = np.where(labels.success, (cost - best) / np.maximum(1.0, np.abs(best)), np.nan)
    excess = np.where(labels.success & ~np.isfinite(best), np.nan, excess)
    excess = np.where(~labels.success & np.isfinite(best), np.inf, excess)
    return Optimality(best_cost=np.where(np.isfinite(best), best, np.nan), cost_excess=excess, best_control=best_u)


def optimality_task(args: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Worker task: ``(teacher, states, costs, success, config)`` -> ``(best_cost, cost_excess)``."""
    from ampc.teacher.base import cached_teacher

    teacher, states, costs, success, config = args
    teacher = cached_teacher(teacher)
    n, nu = len(states), teacher.plant.nu
    labels = Labels(controls=np.zeros((n, nu)), success=np.asarray(success, bool), status=np.full(n, "ok", object),
                    iterations=np.zeros(n, np.int64), solve_time_s=np.zeros(n), cost=np.asarray(costs, float),
                    solver=np.full(n, "", object))
    out = check_optimality(teacher, states, labels, config)
    return out.best_cost, out.cost_excess


def optimality_columns(teacher, table, config: OptimalityConfig, executor=None, *, progress: bool = False,
                       chunk_size: int = 50) -> dict:
    """``best_cost`` and ``cost_excess`` (pyarrow arrays) for the rows of a labelled table."""
    import pyarrow as pa

    from ampc.parallel import SerialExecutor
    from ampc.progress import progress_bar

    executor = executor or SerialExecutor()
    plant = teacher.plant
    states = np.column_stack([table.column(n).to_numpy() for n in plant.state_names]).astype(float)
    costs = table.column("cost").to_numpy().astype(float)
    ok = table.column("solver_status").to_numpy(zero_copy_only=False) == "ok"
    n = len(states)
    best, excess = np.full(n, np.nan), np.full(n, np.nan)
    starts = list(range(0, n, chunk_size))
    tasks = [(teacher, states[a:a + chunk_size], costs[a:a + chunk_size], ok[a:a + chunk_size], config)
             for a in starts]
    with progress_bar(progress, f"optimality ({config.guesses} starts)", n) as advance:
        for i, (b, e) in executor.run(optimality_task, tasks):
            a = starts[i]
            best[a:a + len(b)], excess[a:a + len(b)] = b, e
            advance(len(b))
    return {"best_cost": pa.array(best, pa.float64()), "cost_excess": pa.array(excess, pa.float64())}
