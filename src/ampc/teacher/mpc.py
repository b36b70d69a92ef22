"""The teacher: the nonlinear MPC of SPEC section 2, built in CasADi.

The optimal control problem (OCP), for a measured state ``x0``::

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

* ``"lqr"`` (default): the LQR law ``u = clip(-K x)`` of the linearisation, rolled out through
  ``F`` from ``x0``; slacks set to the bound violations of that rollout.
* ``"zero"``: ``u = 0`` rolled out from ``x0``.

From each guess the label is produced by these steps, the first that succeeds giving the label
(``MPCConfig`` defaults; ``Solution.stage`` records which step it was):

1. ``"presolve"`` (fatrop only, ``presolve=True``): fatrop solves the OCP *without* the soft state
   bounds (no slacks: states and controls only, about half the work per iteration) from the
   guess.  If it converges and its predicted states ``x_1..x_N`` all lie in the box, that
   trajectory with zero slacks satisfies the KKT conditions of the full OCP (every state-bound
   constraint is inactive and the slack bounds carry the penalty's gradient), and it is a local
   minimum of the full OCP: near it the full objective equals the bounds-free one.  It is the label.
2. ``"full"``: the main solver (``solver``, fatrop by default) solves the full OCP from the guess.
   For fatrop the objective is multiplied by ``min(1, 100 / max|grad J(guess)|)``, IPOPT's own
   default gradient-based objective scaling, so that fatrop follows IPOPT's path (and reaches
   IPOPT's local minimum) more often; IPOPT computes the same factor itself.
3. ``"fallback"``: if the main solver fails, ``fallback`` (IPOPT by default) solves the full OCP
   from the same guess.

fatrop's tolerance is ``fatrop_tol`` (default 3e-9 on its scaled KKT conditions; SPEC asks for
1e-8) and its iteration limit ``min(max_iter, fatrop_max_iter)``: its Riccati factorisation loses
precision when state bounds are active at a tiny barrier parameter, so at IPOPT's 1e-10 it stalls
on a few percent of the states, and beyond ~50 iterations it rarely converges at all, while
IPOPT (``tol``, default 1e-10) from the same guess does.  With these settings fatrop's first
control matches IPOPT's to 1e-6 (see ``benchmarks/teacher.py`` and ``tests/teacher``).

With several guesses, each is solved and the successful solution of lowest cost is kept (ties go
to the earlier guess).  The problem is non-convex, so this choice is part of the teacher's
definition: two solvers started from the same guesses may still reach different local minima.

The problem's functions (and the guesses) are compiled to C once per problem and cached on disk
(``jit``, see :mod:`ampc.teacher.jit`); without a C compiler CasADi's virtual machine evaluates
the same expressions.
"""

from __future__ import annotations

import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal, Sequence

import casadi as ca
import numpy as np
import scipy.linalg

from ampc.plants import Plant
from ampc.teacher import jit as _jit

SolverName = Literal["fatrop", "ipopt", "sqpmethod"]
SOLVERS: tuple[str, ...] = ("fatrop", "ipopt", "sqpmethod")
GUESSES: tuple[str, ...] = ("lqr", "zero")
#: Largest objective gradient at the guess after scaling (IPOPT's ``nlp_scaling_max_gradient``).
SCALING_MAX_GRADIENT = 100.0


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
    :param tol: KKT tolerance of IPOPT and sqpmethod (default 1e-10).
    :param max_iter: iteration limit of one solve (default 200).
    :param guesses: deterministic initial guesses, tried in order; lowest cost is kept.
    :param jit: compile the problem's functions to C, cached on disk (:mod:`ampc.teacher.jit`):
        ``None`` (default) when a C compiler is found, ``True`` always (a warning and no
        compilation if it fails), ``False`` never (CasADi's virtual machine, same numbers).
    :param fallback: solver that re-solves, from the same guess, a problem the main solver
        failed on (``None``: no second attempt).  The label records which solver produced it.
    :param fatrop_tol: KKT tolerance of fatrop (default 3e-9, on the scaled problem; see the
        module docstring).
    :param fatrop_max_iter: fatrop's iteration limit is ``min(max_iter, fatrop_max_iter)``
        (default 50: beyond that fatrop seldom converges and the fallback is cheaper).
    :param presolve: with fatrop, first solve the OCP without the soft state bounds and keep it
        when its predicted states stay in the box (step 1 of the module docstring; default True).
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
    jit: bool | None = None
    fallback: str | None = "ipopt"
    fatrop_tol: float = 3e-9
    fatrop_max_iter: int = 50
    presolve: bool = True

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
        if not (self.tol > 0 and self.fatrop_tol > 0):
            raise AmpcError("tolerances must be positive")
        if self.max_iter < 1 or self.fatrop_max_iter < 1:
            raise AmpcError("iteration limits must be at least 1")
        object.__setattr__(self, "guesses", tuple(self.guesses))
        for name in ("q", "r"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, tuple(float(v) for v in value))


@dataclass(frozen=True)
class Solution:
    """One MPC solve: the first control, how the solve went, and the predicted trajectory.

    ``stage`` is the step of the module docstring that produced it: ``"presolve"``, ``"full"``
    or ``"fallback"``.
    """

    control: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time_s: float
    cost: float
    solver: str
    states: np.ndarray = field(repr=False)
    controls: np.ndarray = field(repr=False)
    stage: str = "full"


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


class _Problem:
    """One NLP with its bounds, and the nlpsol instances that solve it (built on demand)."""

    def __init__(self, nlp: dict, lbx, ubx, lbg, ubg, equality: list[bool]) -> None:
        self.nlp, self.equality = nlp, equality
        self.lbx, self.ubx, self.lbg, self.ubg = (ca.DM(np.asarray(v, dtype=float)) for v in (lbx, ubx, lbg, ubg))
        self.lam_x0, self.lam_g0 = ca.DM.zeros(self.lbx.numel()), ca.DM.zeros(self.lbg.numel())
        self.solvers: dict[str, ca.Function] = {}


class MPCTeacher:
    """The MPC as a teacher: ``label(states)`` and ``solve(x0)``.

    :param plant: the plant whose discrete map is the prediction model.
    :param config: MPC settings; defaults per SPEC section 2.
    """

    def __init__(self, plant: Plant, config: MPCConfig | None = None) -> None:
        self.plant = plant
        self.config = config = config or MPCConfig()
        nx, nu = plant.nx, plant.nu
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
        inf = np.full(nx, np.inf)
        x0 = ca.SX.sym("x0", nx)
        sigma = ca.SX.sym("sigma")  # objective scaling (1 for IPOPT and sqpmethod)
        xs = [ca.SX.sym(f"x{k}", nx) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", nu) for k in range(n)]
        ss = [ca.SX.sym(f"s{k + 1}", nx) for k in range(n)]

        # The full OCP: stages (x_k, u_k, s_{k+1}), then x_N.
        w, lbw, ubw, g, lbg, ubg, equality = [], [], [], [], [], [], []
        w1, lbw1, ubw1, g1 = [], [], [], []  # the bounds-free OCP: stages (x_k, u_k), then x_N
        cost = cost1 = 0
        for k in range(n):
            w += [xs[k], us[k], ss[k]]
            lbw += [-inf, plant.u_low, np.zeros(nx)]
            ubw += [inf, plant.u_high, inf]
            w1 += [xs[k], us[k]]
            lbw1 += [-inf, plant.u_low]
            ubw1 += [inf, plant.u_high]
            x_next = f(xs[k], us[k])
            if k == 0:
                g.append(xs[0] - x0), g1.append(xs[0] - x0)
                lbg.append(np.zeros(nx)), ubg.append(np.zeros(nx))
                equality += [True] * nx
            g.append(xs[k + 1] - x_next), g1.append(xs[k + 1] - x_next)
            lbg.append(np.zeros(nx)), ubg.append(np.zeros(nx))
            equality += [True] * nx
            g.append(x_next - ss[k])
            lbg.append(-inf), ubg.append(hi)
            equality += [False] * nx
            g.append(x_next + ss[k])
            lbg.append(lo), ubg.append(inf)
            equality += [False] * nx
            stage = ca.bilin(self.q, xs[k]) + ca.bilin(self.r, us[k])
            cost += stage + cfg.slack_quadratic * ca.sumsqr(ss[k]) + cfg.slack_linear * ca.sum1(ss[k])
            cost1 += stage
        w.append(xs[n]), w1.append(xs[n])
        lbw.append(-inf), ubw.append(inf), lbw1.append(-inf), ubw1.append(inf)
        cost += ca.bilin(self.P, xs[n])
        cost1 += ca.bilin(self.P, xs[n])
        wv, w1v = ca.vertcat(*w), ca.vertcat(*w1)
        self._cost = ca.Function("ocp_cost", [wv, x0], [cost])
        nlp = {"x": wv, "p": ca.vertcat(x0, sigma), "f": sigma * cost, "g": ca.vertcat(*g)}
        self._full = _Problem(nlp, np.concatenate(lbw), np.concatenate(ubw),
                              np.concatenate(lbg), np.concatenate(ubg), equality)
        nlp1 = {"x": w1v, "p": x0, "f": cost1, "g": ca.vertcat(*g1)}
        ng1 = nlp1["g"].numel()
        self._bounds_free = _Problem(nlp1, np.concatenate(lbw1), np.concatenate(ubw1),
                                     np.zeros(ng1), np.zeros(ng1), [True] * ng1)
        self._stage = 2 * nx + nu
        self._presolve = cfg.presolve and cfg.solver == "fatrop"
        # sigma(w, x0): IPOPT's gradient-based objective scaling factor at the point w.
        grad = ca.gradient(cost, wv)
        self._sigma = ca.Function("ocp_sigma", [wv, x0],
                                  [ca.fmin(1, SCALING_MAX_GRADIENT / ca.mmax(ca.fabs(grad)))])
        guesses = [self._guess_function(name) for name in cfg.guesses]
        self._guess = dict(zip(cfg.guesses, guesses))

        # Main solver (compiled when jit allows) and fallback (CasADi's VM: seldom used).
        self.compiled = False
        use_jit = cfg.jit is not False and (_jit.find_compiler() is not None or cfg.jit)
        if use_jit:
            self.compiled = self._build_compiled(cfg.solver, guesses)
        if not self.compiled:
            self._full.solvers[cfg.solver] = self._nlpsol(self._full, cfg.solver)
            if self._presolve:
                self._bounds_free.solvers[cfg.solver] = self._nlpsol(self._bounds_free, cfg.solver)
        if cfg.fallback is not None and cfg.fallback != cfg.solver:
            self._full.solvers[cfg.fallback] = self._nlpsol(self._full, cfg.fallback)

    def _nlpsol(self, problem: _Problem, solver: str, library: str | None = None) -> ca.Function:
        name = f"mpc_{solver}_{'free' if problem is self._bounds_free else 'full'}"
        opts = self._solver_options(solver, problem.equality)
        if library is None:
            return ca.nlpsol(name, solver, problem.nlp, opts)
        opts.pop("expand", None)
        return ca.nlpsol(name, solver, library, opts)

    def _build_compiled(self, solver: str, guesses: list[ca.Function]) -> bool:
        """Compile the main solver's NLP functions (and the guesses) once, cached on disk."""
        problems = [self._full] + ([self._bounds_free] if self._presolve else [])
        sources = []
        for problem in problems:
            src = [_jit.nlp_source(self._nlpsol(problem, solver))]
            if problem is self._full:
                src.append(_jit.function_source(guesses, "guesses"))
            sources.append(src)
        tag = f"{self.plant.name}_{solver}"
        with ThreadPoolExecutor(len(sources)) as pool:  # the compilers run in parallel
            libraries = list(pool.map(lambda s: _jit.compile_functions(tag, s), sources))
        if any(lib is None for lib in libraries):
            if self.config.jit:
                warnings.warn("ampc: jit=True but the MPC functions could not be compiled", stacklevel=4)
            return False
        for problem, lib in zip(problems, libraries):
            problem.solvers[solver] = self._nlpsol(problem, solver, str(lib))
        self._guess = {name: ca.external(g.name(), str(libraries[0])) for name, g in self._guess.items()}
        self.library = libraries[0]
        return True

    def _solver_options(self, solver: str, equality: list[bool]) -> dict:
        cfg = self.config
        opts: dict = {"print_time": False, "expand": True}
        if solver == "ipopt":
            opts["ipopt"] = {"print_level": 0, "sb": "yes", "tol": cfg.tol, "max_iter": cfg.max_iter}
        elif solver == "fatrop":
            opts.update(structure_detection="auto", equality=equality)
            opts["fatrop"] = {"print_level": 0, "tol": cfg.fatrop_tol,
                              "max_iter": min(cfg.max_iter, cfg.fatrop_max_iter)}
        else:  # sqpmethod + qrqp
            opts.update(
                qpsol="qrqp",
                qpsol_options={"print_iter": False, "print_header": False, "error_on_fail": False},
                print_header=False, print_iteration=False, print_status=False,
                tol_pr=cfg.tol, tol_du=cfg.tol, max_iter=cfg.max_iter,
            )
        return opts

    def _guess_function(self, name: str) -> ca.Function:
        """x0 -> (guess of the full OCP, guess of the bounds-free OCP, objective scaling)."""
        plant, n = self.plant, self.config.horizon
        x0 = ca.SX.sym("x0", plant.nx)
        lo, hi = ca.DM(plant.state_low), ca.DM(plant.state_high)
        ulo, uhi = ca.DM(plant.u_low), ca.DM(plant.u_high)
        parts, parts1, x = [], [], x0
        for _ in range(n):
            if name == "lqr":
                u = ca.fmin(ca.fmax(-ca.DM(self.K) @ x, ulo), uhi)
            else:
                u = ca.DM.zeros(plant.nu)
            x_next = plant.discrete(x, u)
            s = ca.fmax(0, ca.fmax(x_next - hi, lo - x_next))
            parts += [x, u, s]
            parts1 += [x, u]
            x = x_next
        parts.append(x)
        parts1.append(x)
        w0 = ca.vertcat(*parts)
        return ca.Function(f"guess_{name}", [x0], [w0, ca.vertcat(*parts1), self._sigma(w0, x0)])

    # ------------------------------------------------------------------ solving
    def _solve_from(self, x0: np.ndarray, guess: str) -> Solution:
        cfg = self.config
        p0 = ca.DM(x0)
        w0, w1, sigma = self._guess[guess](p0)
        attempts = []
        if self._presolve:
            first = self._solve_bounds_free(p0, w1)
            if first.success:
                return first
            attempts.append(first)
        sol = self._solve_with(cfg.solver, p0, w0, float(sigma) if cfg.solver == "fatrop" else 1.0)
        attempts.append(sol)
        if not sol.success and cfg.fallback in self._full.solvers and cfg.fallback != cfg.solver:
            again = self._solve_with(cfg.fallback, p0, w0, 1.0, stage="fallback")
            attempts.append(again)
            if again.success:
                sol = again
        if len(attempts) > 1:  # the label's cost in time and iterations includes every attempt
            sol = Solution(**{**sol.__dict__, "solve_time_s": sum(a.solve_time_s for a in attempts),
                              "iterations": sum(max(a.iterations, 0) for a in attempts)})
        return sol

    def _solve_bounds_free(self, p0: ca.DM, w1: ca.DM) -> Solution:
        """Step 1: the OCP without state bounds; success only if its states stay in the box."""
        plant, n, nx, nu = self.plant, self.config.horizon, self.plant.nx, self.plant.nu
        prob = self._bounds_free
        nlpsol = prob.solvers[self.config.solver]
        start = time.perf_counter()
        out = nlpsol.call([w1, p0, prob.lbx, prob.ubx, prob.lbg, prob.ubg, prob.lam_x0, prob.lam_g0])
        elapsed = time.perf_counter() - start
        stats = nlpsol.stats()
        w = out[0].full().ravel()
        cost = float(out[1])
        stride = nx + nu
        states = np.concatenate([w[: n * stride].reshape(n, stride)[:, :nx], w[n * stride :][None]])
        controls = w[: n * stride].reshape(n, stride)[:, nx:]
        inside = bool(np.all(states[1:] >= plant.state_low) and np.all(states[1:] <= plant.state_high))
        success = bool(stats["success"]) and inside and np.isfinite(cost) and bool(np.all(np.isfinite(w)))
        return Solution(
            control=np.clip(controls[0], plant.u_low, plant.u_high), success=success,
            status="ok" if success else f"{self.config.solver}:presolve",
            iterations=int(stats.get("iter_count", -1)), solve_time_s=elapsed, cost=cost,
            solver=self.config.solver, states=states, controls=controls, stage="presolve",
        )

    def _solve_with(self, solver: str, p0: ca.DM, w0: ca.DM, sigma: float, stage: str = "full") -> Solution:
        prob = self._full
        nlpsol = prob.solvers[solver]
        p = ca.vertcat(p0, sigma)
        start = time.perf_counter()
        out = nlpsol.call([w0, p, prob.lbx, prob.ubx, prob.lbg, prob.ubg, prob.lam_x0, prob.lam_g0])
        elapsed = time.perf_counter() - start
        stats = nlpsol.stats()
        w = out[0].full().ravel()
        cost = float(out[1]) / sigma
        finite = bool(np.all(np.isfinite(w)) and np.isfinite(cost))
        success = bool(stats.get("success", False)) and finite
        raw = stats.get("return_status", "unknown")
        status = "ok" if success else f"{solver}:{raw if finite else 'non_finite'}"
        plant, n = self.plant, self.config.horizon
        nx, nu, stride = plant.nx, plant.nu, self._stage
        body = w[: n * stride].reshape(n, stride)
        states = np.concatenate([body[:, :nx], w[n * stride :][None]])
        controls = body[:, nx : nx + nu]
        control = np.clip(controls[0], plant.u_low, plant.u_high) if finite else np.full(nu, np.nan)
        return Solution(
            control=control, success=success, status=status,
            iterations=int(stats.get("iter_count", -1)), solve_time_s=elapsed, cost=cost,
            solver=solver, states=states, controls=controls, stage=stage,
        )

    def resolve_from(self, x0: Sequence[float], solution: Solution, *, solver: str | None = None) -> Solution:
        """Solve the full OCP again from another solution's trajectory (a local-optimum check).

        Not used for labels (those start from deterministic guesses only); used by tests and
        diagnostics to show that two different labels are two different local minima.
        """
        x0 = np.asarray(x0, dtype=float).reshape(self.plant.nx)
        solver = solver or self.config.solver
        if solver not in self._full.solvers:
            self._full.solvers[solver] = self._nlpsol(self._full, solver)
        lo, hi = self.plant.state_low, self.plant.state_high
        parts = []
        for k in range(self.config.horizon):
            nxt = solution.states[k + 1]
            parts += [solution.states[k], solution.controls[k], np.maximum(0, np.maximum(nxt - hi, lo - nxt))]
        parts.append(solution.states[-1])
        w0, p0 = ca.DM(np.concatenate(parts)), ca.DM(x0)
        sigma = float(self._sigma(w0, p0)) if solver == "fatrop" else 1.0
        return self._solve_with(solver, p0, w0, sigma)

    def cost(self, x0: Sequence[float], states: np.ndarray, controls: np.ndarray) -> float:
        """The full OCP's objective of a trajectory (slacks at their optimal values)."""
        lo, hi = self.plant.state_low, self.plant.state_high
        parts = []
        for k in range(self.config.horizon):
            nxt = states[k + 1]
            parts += [states[k], controls[k], np.maximum(0, np.maximum(nxt - hi, lo - nxt))]
        parts.append(states[-1])
        return float(self._cost(np.concatenate(parts), np.asarray(x0, dtype=float)))

    def solve(self, x0: Sequence[float]) -> Solution:
        """Solve the MPC from ``x0`` from every configured guess; keep the cheapest success."""
        x0 = np.asarray(x0, dtype=float).reshape(self.plant.nx)
        if len(self.config.guesses) == 1:
            return self._solve_from(x0, self.config.guesses[0])
        best: Solution | None = None
        total_time, total_iter = 0.0, 0
        for guess in self.config.guesses:
            sol = self._solve_from(x0, guess)
            total_time += sol.solve_time_s
            total_iter += max(sol.iterations, 0)
            if best is None or (sol.success and (not best.success or sol.cost < best.cost - 1e-12)):
                best = sol
        assert best is not None
        return Solution(**{**best.__dict__, "solve_time_s": total_time, "iterations": total_iter})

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
