"""The teacher: the nonlinear MPC of SPEC section 2, built in CasADi.

The optimal control problem, for a measured state ``x0``::

    minimise   sum_{k=0}^{N-1} (x_k' Q x_k + u_k' R u_k) + x_N' P x_N
               + sum_{k=1}^{N} (rho2 * |s_k|^2 + rho1 * sum(s_k))
    subject to x_0 = x0,  x_{k+1} = F(x_k, u_k),  u_low <= u_k <= u_high,
               low - s_k <= x_k <= high + s_k,  s_k >= 0   (k = 1..N; soft state bounds)

``F`` is the plant's RK4 map, ``P`` the solution of the discrete algebraic Riccati equation of the
linearisation at the origin, and the box ``[low, high]`` the plant's training box.

Decision variables are ordered stage by stage, ``(x_k, u_k, s_{k+1})`` for k = 0..N-1 and then
``x_N``, and each stage's constraints use only that stage's variables (the bound on ``x_{k+1}`` is
written on ``F(x_k, u_k)``), so the structure-exploiting solver fatrop can detect the optimal
control structure; IPOPT and sqpmethod solve the very same NLP.

**The label is a function of the state alone.**  Every solve starts from a deterministic initial
guess computed from ``x0`` only, never from a previous solve.  The guesses (``MPCConfig.guesses``):

* ``"lqr"``: the LQR law ``u = clip(-K x)`` of the linearisation, rolled out through ``F`` from
  ``x0``; slacks set to the bound violations of that rollout.
* ``"zero"``: ``u = 0`` rolled out from ``x0``.

With several guesses, each is solved and the successful solution of lowest cost is kept (ties go
to the earlier guess).  The problem is non-convex, so this choice is part of the teacher's
definition: two solvers started from the same guesses may still reach different local minima.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal, Sequence

import casadi as ca
import numpy as np
import scipy.linalg

from ampc.plants import Plant

SolverName = Literal["fatrop", "ipopt", "sqpmethod"]
SOLVERS: tuple[str, ...] = ("fatrop", "ipopt", "sqpmethod")
GUESSES: tuple[str, ...] = ("lqr", "zero")


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the MPC teacher (SPEC section 2); every default lives here.

    :param horizon: prediction horizon N (control intervals).
    :param q: diagonal of the state weight Q; ``None`` takes the plant's default.
    :param r: diagonal of the control weight R; ``None`` takes the plant's default.
    :param slack_quadratic: weight of the squared slack of the soft state bounds.
    :param slack_linear: weight of the slack itself (an exact L1 penalty).
    :param solver: ``fatrop`` (default, structure-exploiting interior point), ``ipopt``
        (the reference) or ``sqpmethod`` (SQP with the qrqp QP solver).
    :param tol: convergence tolerance on the KKT conditions.
    :param max_iter: iteration limit of one solve.
    :param guesses: deterministic initial guesses, tried in order; lowest cost is kept.
    :param jit: compile the problem's functions with the C compiler (faster solves, ~10 s build).
    :param fallback: solver that re-solves, from the same guess, a problem the main solver
        failed on (``None``: no second attempt).  The label records which solver produced it.
    """

    horizon: int = 20
    q: tuple[float, ...] | None = None
    r: tuple[float, ...] | None = None
    slack_quadratic: float = 1e3
    slack_linear: float = 1e2
    solver: str = "fatrop"
    tol: float = 1e-10
    max_iter: int = 200
    guesses: tuple[str, ...] = ("lqr",)
    jit: bool = False
    fallback: str | None = "ipopt"

    def __post_init__(self) -> None:
        from ampc.errors import AmpcError

        if self.solver not in SOLVERS:
            raise AmpcError(f"unknown solver {self.solver!r}: use one of {', '.join(SOLVERS)}")
        if self.horizon < 1:
            raise AmpcError(f"horizon must be at least 1, got {self.horizon}")
        if self.fallback is not None and self.fallback not in SOLVERS:
            raise AmpcError(f"unknown fallback solver {self.fallback!r}: use one of {', '.join(SOLVERS)}")
        bad = [g for g in self.guesses if g not in GUESSES]
        if bad or not self.guesses:
            raise AmpcError(f"unknown initial guess(es) {bad}: use some of {', '.join(GUESSES)}")
        object.__setattr__(self, "guesses", tuple(self.guesses))
        for name in ("q", "r"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, tuple(float(v) for v in value))


@dataclass(frozen=True)
class Solution:
    """One MPC solve: the first control, how the solve went, and the predicted trajectory."""

    control: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time_s: float
    cost: float
    solver: str
    states: np.ndarray = field(repr=False)
    controls: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Labels:
    """Labels of a batch of states, one row per state, in the order given."""

    controls: np.ndarray  # (n, nu)
    success: np.ndarray  # (n,) bool
    status: np.ndarray  # (n,) str: "ok" or "<solver>:<raw status>"
    iterations: np.ndarray  # (n,) int
    solve_time_s: np.ndarray  # (n,) float
    cost: np.ndarray  # (n,) float
    solver: np.ndarray  # (n,) str: the solver that produced the label

    def __len__(self) -> int:
        return len(self.controls)

    @staticmethod
    def concatenate(parts: Sequence["Labels"]) -> "Labels":
        return Labels(*(np.concatenate([getattr(p, f) for p in parts]) for f in Labels.__dataclass_fields__))


def lqr(plant: Plant, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR of the linearisation at the origin: gain K (u = -K x) and Riccati matrix P."""
    a, b = plant.linearise()
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    return k, p


class MPCTeacher:
    """The MPC as a teacher: ``label(states)`` and ``solve(x0)``.

    :param plant: the plant whose discrete map is the prediction model.
    :param config: MPC settings; defaults per SPEC section 2.
    """

    def __init__(self, plant: Plant, config: MPCConfig | None = None) -> None:
        self.plant = plant
        self.config = config = config or MPCConfig()
        nx, nu, n = plant.nx, plant.nu, config.horizon
        self.q = np.diag(config.q if config.q is not None else (plant.cost_q or (1.0,) * nx))
        self.r = np.diag(config.r if config.r is not None else (plant.cost_r or (1.0,) * nu))
        if self.q.shape != (nx, nx) or self.r.shape != (nu, nu):
            from ampc.errors import AmpcError

            raise AmpcError(f"q needs {nx} entries and r needs {nu} for plant {plant.name!r}")
        self.K, self.P = lqr(plant, self.q, self.r)
        self._build()

    # ------------------------------------------------------------------ problem
    def _build(self) -> None:
        plant, cfg = self.plant, self.config
        nx, nu, n = plant.nx, plant.nu, cfg.horizon
        f = plant.discrete
        lo, hi = plant.state_low, plant.state_high
        x0 = ca.SX.sym("x0", nx)
        xs = [ca.SX.sym(f"x{k}", nx) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", nu) for k in range(n)]
        ss = [ca.SX.sym(f"s{k + 1}", nx) for k in range(n)]
        w, lbw, ubw, g, lbg, ubg, equality = [], [], [], [], [], [], []
        inf = np.full(nx, np.inf)
        cost = 0
        for k in range(n):
            w += [xs[k], us[k], ss[k]]
            lbw += [-inf, plant.u_low, np.zeros(nx)]
            ubw += [inf, plant.u_high, inf]
            x_next = f(xs[k], us[k])
            if k == 0:
                g.append(xs[0] - x0)
                lbg.append(np.zeros(nx)), ubg.append(np.zeros(nx))
                equality += [True] * nx
            g.append(xs[k + 1] - x_next)
            lbg.append(np.zeros(nx)), ubg.append(np.zeros(nx))
            equality += [True] * nx
            g.append(x_next - ss[k])
            lbg.append(-inf), ubg.append(hi)
            equality += [False] * nx
            g.append(x_next + ss[k])
            lbg.append(lo), ubg.append(inf)
            equality += [False] * nx
            cost += ca.bilin(self.q, xs[k]) + ca.bilin(self.r, us[k])
            cost += cfg.slack_quadratic * ca.sumsqr(ss[k]) + cfg.slack_linear * ca.sum1(ss[k])
        w.append(xs[n])
        lbw.append(-inf), ubw.append(inf)
        cost += ca.bilin(self.P, xs[n])
        nlp = {"x": ca.vertcat(*w), "p": x0, "f": cost, "g": ca.vertcat(*g)}
        self._lbx, self._ubx = np.concatenate(lbw), np.concatenate(ubw)
        self._lbg, self._ubg = np.concatenate(lbg), np.concatenate(ubg)
        self._stage = 2 * nx + nu
        self._nlp, self._equality = nlp, equality
        self._solvers = {cfg.solver: ca.nlpsol("mpc", cfg.solver, nlp, self._solver_options(cfg.solver, equality))}
        if cfg.fallback is not None and cfg.fallback != cfg.solver:
            self._solvers[cfg.fallback] = ca.nlpsol(
                "mpc_fallback", cfg.fallback, nlp, self._solver_options(cfg.fallback, equality)
            )
        self._guess = {name: self._guess_function(name) for name in cfg.guesses}

    def _solver_options(self, solver: str, equality: list[bool]) -> dict:
        cfg = self.config
        opts: dict = {"print_time": False, "expand": True}
        if cfg.jit:
            opts.update(jit=True, compiler="shell", jit_options={"flags": ["-O2"], "verbose": False})
        if solver == "ipopt":
            opts["ipopt"] = {"print_level": 0, "sb": "yes", "tol": cfg.tol, "max_iter": cfg.max_iter}
        elif solver == "fatrop":
            opts.update(structure_detection="auto", equality=equality)
            opts["fatrop"] = {"print_level": 0, "tol": cfg.tol, "max_iter": cfg.max_iter}
        else:  # sqpmethod + qrqp
            opts.update(
                qpsol="qrqp",
                qpsol_options={"print_iter": False, "print_header": False, "error_on_fail": False},
                print_header=False, print_iteration=False, print_status=False,
                tol_pr=cfg.tol, tol_du=cfg.tol, max_iter=cfg.max_iter,
            )
        return opts

    def _guess_function(self, name: str) -> ca.Function:
        """A CasADi function x0 -> initial guess of all decision variables (deterministic)."""
        plant, n = self.plant, self.config.horizon
        x0 = ca.SX.sym("x0", plant.nx)
        lo, hi = ca.DM(plant.state_low), ca.DM(plant.state_high)
        ulo, uhi = ca.DM(plant.u_low), ca.DM(plant.u_high)
        parts, x = [], x0
        for _ in range(n):
            if name == "lqr":
                u = ca.fmin(ca.fmax(-ca.DM(self.K) @ x, ulo), uhi)
            else:
                u = ca.DM.zeros(plant.nu)
            x_next = plant.discrete(x, u)
            s = ca.fmax(0, ca.fmax(x_next - hi, lo - x_next))
            parts += [x, u, s]
            x = x_next
        parts.append(x)
        return ca.Function(f"guess_{name}", [x0], [ca.vertcat(*parts)])

    # ------------------------------------------------------------------ solving
    def _solve_from(self, x0: np.ndarray, guess: str) -> Solution:
        w0 = self._guess[guess](x0)
        sol = self._solve_with(self.config.solver, x0, w0)
        if not sol.success and self.config.fallback in self._solvers and self.config.fallback != sol.solver:
            again = self._solve_with(self.config.fallback, x0, w0)
            spent = {"solve_time_s": sol.solve_time_s + again.solve_time_s,
                     "iterations": max(sol.iterations, 0) + max(again.iterations, 0)}
            sol = Solution(**{**(again if again.success else sol).__dict__, **spent})
        return sol

    def _solve_with(self, solver: str, x0: np.ndarray, w0: ca.DM) -> Solution:
        nlpsol = self._solvers[solver]
        start = time.perf_counter()
        out = nlpsol(x0=w0, p=x0, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        elapsed = time.perf_counter() - start
        stats = nlpsol.stats()
        w = np.asarray(out["x"]).ravel()
        cost = float(out["f"])
        finite = bool(np.all(np.isfinite(w)) and np.isfinite(cost))
        success = bool(stats.get("success", False)) and finite
        raw = stats.get("return_status", "unknown")
        status = "ok" if success else f"{solver}:{raw if finite else 'non_finite'}"
        plant, n = self.plant, self.config.horizon
        stage = self._stage
        states = np.stack([w[k * stage : k * stage + plant.nx] for k in range(n)] + [w[n * stage :]])
        controls = np.stack([w[k * stage + plant.nx : k * stage + plant.nx + plant.nu] for k in range(n)])
        control = np.clip(controls[0], plant.u_low, plant.u_high) if finite else np.full(plant.nu, np.nan)
        return Solution(
            control=control, success=success, status=status,
            iterations=int(stats.get("iter_count", -1)), solve_time_s=elapsed, cost=cost,
            solver=solver, states=states, controls=controls,
        )

    def resolve_from(self, x0: Sequence[float], solution: Solution, *, solver: str | None = None) -> Solution:
        """Solve again from another solution's trajectory (a check that it is a local optimum).

        Not used for labels (those start from deterministic guesses only); used by tests and
        diagnostics to show that two different labels are two different local minima.
        """
        x0 = np.asarray(x0, dtype=float).reshape(self.plant.nx)
        solver = solver or self.config.solver
        if solver not in self._solvers:
            self._solvers[solver] = ca.nlpsol("mpc_" + solver, solver, self._nlp, self._solver_options(solver, self._equality))
        lo, hi = self.plant.state_low, self.plant.state_high
        parts = []
        for k in range(self.config.horizon):
            nxt = solution.states[k + 1]
            parts += [solution.states[k], solution.controls[k], np.maximum(0, np.maximum(nxt - hi, lo - nxt))]
        parts.append(solution.states[-1])
        return self._solve_with(solver, x0, ca.DM(np.concatenate(parts)))

    def solve(self, x0: Sequence[float]) -> Solution:
        """Solve the MPC from ``x0`` from every configured guess; keep the cheapest success."""
        x0 = np.asarray(x0, dtype=float).reshape(self.plant.nx)
        best: Solution | None = None
        total_time, total_iter = 0.0, 0
        for guess in self.config.guesses:
            sol = self._solve_from(x0, guess)
            total_time += sol.solve_time_s
            total_iter += max(sol.iterations, 0)
            if best is None or (sol.success and (not best.success or sol.cost < best.cost - 1e-12)):
                best = sol
        assert best is not None
        if len(self.config.guesses) > 1:
            best = Solution(**{**best.__dict__, "solve_time_s": total_time, "iterations": total_iter})
        return best

    def label(self, states: np.ndarray) -> Labels:
        """Label each row of ``states`` (n, nx) with the MPC's first control (sequentially)."""
        states = np.atleast_2d(np.asarray(states, dtype=float))
        sols = [self.solve(x) for x in states]
        return Labels(
            controls=np.array([s.control for s in sols]).reshape(len(sols), self.plant.nu),
            success=np.array([s.success for s in sols], dtype=bool),
            status=np.array([s.status for s in sols], dtype=object),
            iterations=np.array([s.iterations for s in sols], dtype=np.int64),
            solve_time_s=np.array([s.solve_time_s for s in sols], dtype=float),
            cost=np.array([s.cost for s in sols], dtype=float),
            solver=np.array([s.solver for s in sols], dtype=object),
        )

    def act(self, states: np.ndarray) -> np.ndarray:
        """The controller interface of :mod:`ampc.sim`: controls for a batch of states."""
        return self.label(states).controls
