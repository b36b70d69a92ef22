"""Which starts can any controller hold?  The smallest excursion a control sequence can achieve.

The success criterion counts an inside episode as a success only if its state never leaves
``exit_scale`` x B (1.05 x the training box).  From some starts near a corner of B no admissible
control sequence can do that: the plant is already moving out too fast for the control bounds
to stop it.  Every controller fails there -- the MPC, any learned policy -- so such starts cap the
success rate that any controller can reach on a set of evaluation states.  This module finds
them, so that a failure can be told apart as the policy's fault or the plant's.

For a start ``x0`` in B, :func:`min_excursion` solves the *minimum-excursion problem*::

    minimise   t
    subject to x_0 = x0,  x_{k+1} = F(x_k, u_k),  u_low <= u_k <= u_high   (k = 0..H-1)
               |x_k - c| <= t * h  (elementwise; k = 1..H)

with ``F`` the plant's discrete map, ``c`` and ``h`` the centre and half-widths of B.  Its optimum
``t*`` is the smallest excursion, relative to B, over the first ``H`` steps.  A trajectory of
``T >= H`` steps visits those ``H`` steps too, so if ``t* > exit_scale`` no controller keeps the
state in ``exit_scale`` x B over an episode of ``T`` steps either: the start is *unholdable*, and
no controller can succeed from it.  (The converse is not claimed: ``t* <= exit_scale`` over ``H``
steps does not prove that an episode succeeds.)

The problem is non-convex (the dynamics are nonlinear), so IPOPT finds a local minimum.  It is
started from several trajectories (each made feasible by setting ``t`` to its own excursion) --
the MPC's closed loop from ``x0`` when given, the clipped LQR law and zero controls rolled out
from ``x0``, and seeded random control sequences -- and the lowest ``t*`` is kept.  A start is
then called unholdable when every local minimum found leaves ``exit_scale`` x B: strong
evidence, not a proof.  The evaluator checks only
starts whose MPC episode failed by leaving the box (an MPC success is itself a witness that the
start is holdable).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import casadi as ca
import numpy as np

from ampc.evaluate.config import DEFAULT_HORIZON, DEFAULT_RANDOM_GUESSES  # noqa: F401 (the defaults, once)
from ampc.parallel import Executor
from ampc.plants import Plant


@dataclass(frozen=True)
class Excursion:
    """The smallest excursion found from one start.

    :ivar excursion: ``t*``, the largest ``|x_k - c| / h`` over ``k = 1..H`` of the best control
        sequence found (``inf`` if no solve succeeded).
    :ivar holdable: ``excursion <= exit_scale``.
    :ivar guess: index of the initial trajectory whose solve gave ``excursion``.
    :ivar solves: solves that converged, of those tried.
    """

    excursion: float
    holdable: bool
    guess: int
    solves: int


_SOLVERS: dict[tuple[int, int], tuple[Plant, ca.Function]] = {}


def _solver(plant: Plant, horizon: int) -> ca.Function:
    key = (id(plant), horizon)
    if key not in _SOLVERS or _SOLVERS[key][0] is not plant:
        _SOLVERS[key] = (plant, _build_solver(plant, horizon))
    return _SOLVERS[key][1]


def _build_solver(plant: Plant, horizon: int) -> ca.Function:
    nx, nu, h = plant.nx, plant.nu, horizon
    x = ca.SX.sym("x", nx, h + 1)
    u = ca.SX.sym("u", nu, h)
    t = ca.SX.sym("t")
    x0 = ca.SX.sym("x0", nx)
    centre = plant.state_box.mean(axis=1)
    half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    g = [x[:, 0] - x0]
    for k in range(h):
        g.append(x[:, k + 1] - plant.discrete(x[:, k], u[:, k]))
        dev = (x[:, k + 1] - centre) / half
        g.append(dev - t)   # <= 0
        g.append(-dev - t)  # <= 0
    w = ca.vertcat(ca.vec(x), ca.vec(u), t)
    nlp = {"x": w, "p": x0, "f": t, "g": ca.vertcat(*g)}
    opts = {"print_time": False, "ipopt": {"print_level": 0, "tol": 1e-9, "max_iter": 500,
                                           "sb": "yes"}}
    return ca.nlpsol("min_excursion", "ipopt", nlp, opts)


def _bounds(plant: Plant, horizon: int) -> dict:
    nx, h, inf = plant.nx, horizon, np.inf
    lbw = np.concatenate([np.full(nx * (h + 1), -inf), np.tile(plant.u_low, h), [0.0]])
    ubw = np.concatenate([np.full(nx * (h + 1), inf), np.tile(plant.u_high, h), [inf]])
    # rows of g: x_0 - x0, then per stage the dynamics (= 0) and the two excursion rows (<= 0)
    stage_lb = np.concatenate([np.zeros(nx), np.full(2 * nx, -inf)])
    lbg = np.concatenate([np.zeros(nx), np.tile(stage_lb, h)])
    return {"lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": np.zeros(nx + 3 * nx * h)}


def relative_excursion(plant: Plant, states: np.ndarray) -> np.ndarray:
    """``max_i |x_i - c_i| / h_i`` of each state (1 on the boundary of B)."""
    centre = plant.state_box.mean(axis=1)
    half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    return np.max(np.abs(np.asarray(states, dtype=float) - centre) / half, axis=-1)


def rollout_controls(plant: Plant, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """The states of ``controls`` (clipped to the bounds) applied from ``x0``.

    :param controls: ``(H, nu)``, or ``(G, H, nu)`` for ``G`` sequences at once.
    :returns: ``(H + 1, nx)``, or ``(G, H + 1, nx)``.
    """
    u = np.clip(np.asarray(controls, dtype=float), plant.u_low, plant.u_high)
    single = u.ndim == 2
    u = u[None] if single else u
    xs = [np.broadcast_to(np.asarray(x0, dtype=float), (len(u), plant.nx))]
    for k in range(u.shape[1]):
        xs.append(plant.step(xs[-1], u[:, k]))
    out = np.stack(xs, axis=1)
    return out[0] if single else out


def lqr_guess(plant: Plant, x0: np.ndarray, gain: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The clipped LQR law ``u = clip(-K x)`` rolled out from ``x0`` for ``horizon`` steps."""
    xs, us = [np.asarray(x0, dtype=float)], []
    for _ in range(horizon):
        u = np.clip(-np.asarray(gain) @ xs[-1], plant.u_low, plant.u_high)
        us.append(u)
        xs.append(plant.step(xs[-1][None, :], u[None, :])[0])
    return np.array(xs), np.array(us)


def min_excursion(
    plant: Plant,
    x0: np.ndarray,
    *,
    guesses: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    horizon: int = DEFAULT_HORIZON,
    exit_scale: float = 1.05,
    random_guesses: int = DEFAULT_RANDOM_GUESSES,
    seed: int = 0,
    stop_when_holdable: bool = False,
) -> Excursion:
    """The smallest excursion from ``x0`` that a control sequence of ``horizon`` steps achieves.

    :param plant: the plant (its discrete map, training box and control bounds).
    :param x0: the start, ``(nx,)``.
    :param guesses: initial trajectories ``(states (>= H + 1, nx), controls (>= H, nu))`` from
        ``x0``, e.g. the MPC's closed loop; only their first ``horizon`` steps are used.  Zero
        controls rolled out from ``x0`` are always tried after them, then ``random_guesses``
        control sequences drawn uniformly in the control bounds (independently per step).
    :param random_guesses: how many random control sequences start the problem too.
    :param seed: seeds the random control sequences (``np.random.default_rng(seed)``), so the
        result is a function of the arguments alone.
    :param horizon: ``H``, the steps of the problem (see the module docstring).
    :param exit_scale: the box, relative to B, that a successful episode never leaves.
    :returns: the best :class:`Excursion` found.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    x0 = np.asarray(x0, dtype=float).reshape(plant.nx)
    solver, bounds = _solver(plant, horizon), _bounds(plant, horizon)
    zero = np.zeros((horizon, plant.nu))
    trials = [(np.asarray(s, dtype=float)[: horizon + 1], np.asarray(u, dtype=float)[:horizon])
              for s, u in guesses] + [(rollout_controls(plant, x0, zero), zero)]
    if random_guesses > 0:
        u = np.random.default_rng(seed).uniform(plant.u_low, plant.u_high,
                                                size=(random_guesses, horizon, plant.nu))
        trials += list(zip(rollout_controls(plant, x0, u), u))
    best, best_guess, solved = np.inf, -1, 0
    for i, (xs, us) in enumerate(trials):
        if xs.shape != (horizon + 1, plant.nx) or us.shape != (horizon, plant.nu):
            raise ValueError(f"guess {i} must have {horizon + 1} states and {horizon} controls, "
                             f"got {xs.shape} and {us.shape}")
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
            continue
        t0 = float(np.max(relative_excursion(plant, xs[1:])))
        w0 = np.concatenate([xs.reshape(-1), np.clip(us, plant.u_low, plant.u_high).reshape(-1), [t0]])
        sol = solver(x0=w0, p=x0, **bounds)
        if not solver.stats()["success"]:
            continue
        solved += 1
        t = float(sol["f"])
        if t < best:
            best, best_guess = t, i
        if stop_when_holdable and best <= exit_scale:
            break
    return Excursion(excursion=best, holdable=bool(best <= exit_scale), guess=best_guess, solves=solved)


def _min_excursion_task(task: tuple) -> "Excursion":
    """One failing start's :func:`min_excursion` (a picklable task for an executor)."""
    plant, x0, guesses, steps, exit_scale, random_guesses, seed = task
    return min_excursion(plant, x0, guesses=guesses, horizon=steps, exit_scale=exit_scale,
                         random_guesses=random_guesses, seed=seed, stop_when_holdable=True)


def check_starts(
    plant: Plant,
    states: np.ndarray,
    controls: np.ndarray,
    succeeded: np.ndarray,
    *,
    gain: np.ndarray | None = None,
    horizon: int = DEFAULT_HORIZON,
    random_guesses: int = DEFAULT_RANDOM_GUESSES,
    exit_scale: float = 1.05,
    seed: int = 0,
    advance: Callable[[int], None] | None = None,
    executor: Executor | None = None,
) -> dict:
    """Which starts of a set of episodes some controller could hold (module docstring).

    A start whose episode succeeded is holdable (the episode is the witness); from each other
    start :func:`min_excursion` is solved, started from that episode's trajectory, the clipped
    LQR law (with ``gain``) and the random sequences.

    :param plant: the simulated plant.
    :param states: ``(n, T + 1, nx)`` trajectories of a controller (the MPC) from starts in B.
    :param controls: ``(n, T, nu)`` its controls.
    :param succeeded: ``(n,)`` which episodes succeeded.
    :param gain: the LQR gain ``K`` of the linearisation (``u = -K x``), or ``None``.
    :param advance: called with 1 after each failing start is checked (a progress bar).
    :param executor: solves the failing starts' problems in its workers (each start's result is
        that of a solve in this process: every start has its own seed); default here, one by one.
    :returns: a JSON-ready dict: ``holdable`` (``(n,)`` booleans as a list), ``unholdable``
        (their indices), ``checked`` (indices of the failed episodes that were checked),
        ``excursion`` (of each checked start: ``t*`` where it is unholdable, else the first
        excursion found within ``exit_scale``), ``success_upper_bound`` (share of holdable
        starts: no controller succeeds more often on these starts), and the settings.
    """
    x = np.asarray(states, dtype=float)
    u = np.asarray(controls, dtype=float)
    ok = np.asarray(succeeded, dtype=bool)
    if not np.all(plant.in_box(x[:, 0])):
        raise ValueError("check_starts needs starts in the training box (an outside start may leave "
                         "1.05 x B before it first enters B)")
    steps = min(horizon, u.shape[1])
    holdable = ok.copy()
    failing = np.flatnonzero(~ok)
    tasks = []
    for i in failing:
        guesses = []
        if np.all(np.isfinite(x[i, : steps + 1])) and np.all(np.isfinite(u[i, :steps])):
            guesses.append((x[i, : steps + 1], u[i, :steps]))
        if gain is not None:
            guesses.append(lqr_guess(plant, x[i, 0], gain, steps))
        tasks.append((plant, x[i, 0], guesses, steps, exit_scale, random_guesses, seed))
    found: list[Excursion | None] = [None] * len(tasks)
    solved = (executor.run(_min_excursion_task, tasks) if executor is not None and executor.workers > 1
              and len(tasks) > 1 else ((k, _min_excursion_task(t)) for k, t in enumerate(tasks)))
    for k, e in solved:
        found[k] = e
        if advance is not None:
            advance(1)
    checked = [int(i) for i in failing]
    excursion = []
    for i, e in zip(failing, found):
        holdable[i] = e.holdable
        excursion.append(float(e.excursion))
    n = len(ok)
    return {
        "horizon": int(steps), "random_guesses": int(random_guesses), "exit_scale": float(exit_scale),
        "checked": checked, "excursion": excursion,
        "unholdable": [int(i) for i in np.flatnonzero(~holdable)],
        "holdable": holdable.tolist(),
        "success_upper_bound": float(np.mean(holdable)) if n else float("nan"),
    }
