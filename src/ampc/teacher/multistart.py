"""A teacher that solves each state from several starts and chooses among the local minima.

The MPC's OCP is non-convex: from its one deterministic guess (the clipped LQR law) the teacher
finds *a* local minimum, and :mod:`ampc.teacher.optimality` shows that a few percent of the labels
have a cheaper one.  :class:`MultiStartTeacher` wraps ampc's MPC teacher and solves every state
also from ``starts - 1`` more (the deterministic guesses of :func:`~ampc.teacher.optimality.
extra_guess_names`: zero controls, then seeded random control sequences), then keeps

* ``selection = "cheapest"``: the solution of lowest cost (the *K-start MPC*).  Its label map can
  jump where two minima trade places, which is what an imitation learner cannot fit;
* ``selection = "nearest"``: among the solutions whose cost is within ``tolerance`` (relative,
  ``(cost - best) / max(1, |best|)``) of the cheapest, the one whose first control is nearest to a
  *reference* controller's (in units of each control's half-range).  The reference (in DAgger: the
  current policy) also gives one more start: its own predicted rollout on the model from the
  state, so that the minimum the policy is heading for is among the candidates.  This keeps the
  label map continuous along the policy's own trajectories wherever the costs allow.

Every solve of every start counts: ``Labels.iterations`` adds them up and ``solve_time_s`` is
the total, so a label budget stated in solves can count ``starts`` per label.  A row whose
chosen solution is not the teacher's own loses its sensitivity (``nan``): the Jacobian belongs to
the teacher's minimum.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ampc.teacher.base import Labels, Teacher, TeacherError, cached_teacher
from ampc.teacher.optimality import extra_guess_names, guess_controls, solve_from_guess

#: The selections among the local minima found (see the module docstring).
SELECTIONS: tuple[str, ...] = ("cheapest", "nearest")

#: ``reference(states (n, nx), params (n, np) or None) -> controls (n, nu)``.
Reference = Callable[[np.ndarray, "np.ndarray | None"], np.ndarray]


@dataclass(frozen=True)
class MultiStartConfig:
    """Settings of the multi-start teacher (every default lives here).

    :param starts: ``K``, the solves per state including the teacher's own (``nearest``: the
        reference's rollout is one of them when a reference is given).
    :param selection: ``cheapest`` or ``nearest`` (see the module docstring).
    :param tolerance: ``nearest``: the relative cost window above the cheapest solution found.
    :param seed: seeds the random control sequences among the starts.
    """

    starts: int = 3
    selection: str = "cheapest"
    tolerance: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        if self.starts < 1:
            raise TeacherError(f"multi-start teacher: starts must be at least 1, got {self.starts}")
        if self.selection not in SELECTIONS:
            raise TeacherError(f"multi-start teacher: unknown selection {self.selection!r}: use "
                               f"{' or '.join(SELECTIONS)}")
        if not self.tolerance >= 0:
            raise TeacherError(f"multi-start teacher: tolerance must be >= 0, got {self.tolerance}")


def reference_rollout(plant, reference: Reference, states: np.ndarray, params: np.ndarray | None,
                      horizon: int) -> np.ndarray:
    """The reference controller's closed loop on the model from each state: ``(n, horizon, nu)``
    clipped controls (non-finite ones replaced by zero)."""
    x, seq = np.array(states, dtype=float), []
    for _ in range(horizon):
        with np.errstate(all="ignore"):
            u = np.clip(np.asarray(reference(x, params), dtype=float).reshape(len(x), plant.nu),
                        plant.u_low, plant.u_high)
        u = np.where(np.isfinite(u), u, 0.0)
        seq.append(u)
        with np.errstate(all="ignore"):
            x = plant.step(x, u)
        x = np.where(np.isfinite(x), x, states)
    return np.stack(seq, axis=1)


class MultiStartTeacher:
    """ampc's MPC teacher solved from ``config.starts`` starts per state (module docstring).

    :param teacher: ampc's MPC teacher (it solves from a given trajectory: ``resolve_from``).
    :param config: the starts and the selection.
    :param reference: ``nearest``: the controller whose action anchors the choice and whose
        rollout is one more start (``None``: the teacher's own label anchors it).
    :param version: a string that identifies the reference (part of the fingerprint: in DAgger,
        a digest of the policy's weights).
    """

    def __init__(self, teacher: Teacher, config: MultiStartConfig | None = None, *,
                 reference: Reference | None = None, version: str = "") -> None:
        if not hasattr(teacher, "resolve_from"):
            raise TeacherError("a multi-start teacher needs ampc's MPC teacher (it solves from more initial "
                               f"guesses); this teacher is a {type(teacher).__name__}")
        self.base, self.config = teacher, config or MultiStartConfig()
        self.reference, self.version = reference, version
        self.plant = teacher.plant
        self.name = f"{teacher.name}, {self.config.starts} starts ({self.config.selection})"

    def __getattr__(self, name: str):
        # the OCP, K, the closed-loop cost, ...: the wrapped teacher's (never for dunders or our own)
        if name.startswith("__") or name in ("base", "config", "reference", "version"):
            raise AttributeError(name)
        return getattr(self.base, name)

    def fingerprint(self) -> str:
        c = self.config
        key = f"{self.base.fingerprint()}|multistart|{c.starts}|{c.selection}|{c.tolerance!r}|{c.seed}|{self.version}"
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def describe(self) -> dict:
        return {**self.base.describe(), "multistart": dataclasses.asdict(self.config),
                "reference": self.version or None}

    def label(self, states: np.ndarray, params: np.ndarray | None = None) -> Labels:
        base = cached_teacher(self.base)
        states = np.atleast_2d(np.asarray(states, dtype=float))
        n, plant, cfg = len(states), self.plant, self.config
        t0 = time.perf_counter()
        labels = base.label(states, params)
        use_reference = cfg.selection == "nearest" and self.reference is not None
        names = extra_guess_names(base, cfg.starts - (1 if use_reference else 0))
        guesses: list[np.ndarray] = [np.stack([guess_controls(base, x, g, cfg.seed) for x in states]) for g in names]
        anchor = np.asarray(labels.controls, dtype=float)
        if use_reference:
            assert self.reference is not None
            anchor = np.asarray(self.reference(states, params), dtype=float).reshape(n, plant.nu)
            guesses.insert(0, reference_rollout(plant, self.reference, states, params, base.ocp.horizon))
        cost = np.full((n, 1 + len(guesses)), np.inf)  # per start; the teacher's own is start 0
        cost[:, 0] = np.where(labels.success, labels.cost, np.inf)
        control = np.repeat(np.asarray(labels.controls, dtype=float)[:, None], 1 + len(guesses), axis=1)
        sequence = None  # (n, starts, N, nu) where the teacher gives whole sequences
        if labels.sequence is not None:
            sequence = np.repeat(np.asarray(labels.sequence, dtype=float)[:, None], 1 + len(guesses), axis=1)
        solver = np.repeat(np.asarray(labels.solver, dtype=object)[:, None], 1 + len(guesses), axis=1)
        iterations = np.asarray(labels.iterations, dtype=np.int64).copy()
        for j, seq in enumerate(guesses, start=1):
            for i in range(n):
                sol = solve_from_guess(base, states[i], seq[i], None if params is None else params[i])
                iterations[i] += max(int(sol.iterations), 0)
                if sol.success and np.isfinite(sol.cost):
                    cost[i, j], control[i, j], solver[i, j] = sol.cost, sol.control, f"{sol.solver}+start{j}"
                    if sequence is not None:
                        sequence[i, j] = sol.controls
        best = cost.min(axis=1)
        if cfg.selection == "cheapest":
            choice = cost.argmin(axis=1)  # ties: the teacher's own (the first)
        else:
            half = (plant.u_high - plant.u_low) / 2.0
            distance = np.linalg.norm((control - anchor[:, None]) / half, axis=2)
            window = cost <= best[:, None] + cfg.tolerance * np.maximum(1.0, np.abs(best))[:, None]
            choice = np.where(window, distance, np.inf).argmin(axis=1)
        found = np.isfinite(best)
        choice = np.where(found, choice, 0)
        rows = np.arange(n)
        moved = choice != 0
        out = dataclasses.replace(
            labels, controls=control[rows, choice], cost=np.where(found, cost[rows, choice], labels.cost),
            success=labels.success | found,
            status=np.where(found, "ok", labels.status).astype(object),
            solver=solver[rows, choice],
            sequence=None if sequence is None else sequence[rows, choice], iterations=iterations, solve_time_s=np.full(n, (time.perf_counter() - t0) / max(n, 1)))
        if moved.any():
            if out.jacobian_state is not None:
                out = dataclasses.replace(out, jacobian_state=_drop(out.jacobian_state, moved),
                                          jacobian_param=None if out.jacobian_param is None
                                          else _drop(out.jacobian_param, moved))
        return out


def _drop(values: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``values`` with ``rows`` set to ``nan`` (a field that belongs to the teacher's own minimum)."""
    values = np.array(values, dtype=float)
    values[rows] = np.nan
    return values
