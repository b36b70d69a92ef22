"""The teacher: ampc's nonlinear MPC on an :class:`ampc.ocp.OCP`, built in CasADi.

The OCP (:mod:`ampc.ocp`) says what is optimised; :mod:`ampc.teacher.problem` transcribes it
into NLPs; this module holds the solvers and the solve sequence.  The default OCP of a plant is
the default OCP's, for a measured state ``x0``::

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

**Two paths.**  The steps below are those of the *fast path*, for an OCP of the default OCP's form
(:attr:`ampc.ocp.OCP.is_standard`: any costs of ``x``, ``u`` and the parameters, full ``Q`` and
``R`` included, a plant parameter in the prediction model, the soft box and the control bounds as
the only inequalities).  Its presolve (step 1) and refine
(step 3) rest on that form: a solution of the OCP without bounds is one of the full OCP if its
states stay in the box, and the refine step's test compares the box's multipliers with
``slack_linear``; neither needs a quadratic cost.  Every other OCP (path constraints, a hard or
no box, a terminal set, an input rate) takes the *general path*: steps 2 (without
refine), 4 and 5 on the full NLP of :mod:`ampc.teacher.problem` -- fatrop from the pushed, scaled
guess, IPOPT's polish where fatrop stalls near a solution, IPOPT's fallback from the guess.  With
an input-rate term the labelled state is ``(x, u_prev)`` (:attr:`ampc.ocp.OCP.label_plant`, the
teacher's :attr:`MPCTeacher.plant`); with parameters, ``label(states, params)`` takes one row of
parameters per state (default: their nominal values).

**The label is a function of the state alone.**  Every solve starts from a deterministic initial
guess computed from ``x0`` only, never from a previous solve.  The guesses (``MPCConfig.guesses``):

* ``"lqr"`` (default): the LQR law ``u = clip(-K x)`` of the linearisation, rolled out through
  ``F`` from ``x0``; slacks set to the bound violations of that rollout (of the box and of the
  soft path constraints).  ``K`` is :attr:`ampc.ocp.OCP.lqr_gain`, from the OCP's ``Q`` and ``R``
  also where a custom cost replaces ``x'Qx + u'Ru`` (it is only a starting point).
* ``"zero"``: ``u = 0`` rolled out from ``x0``.

From a guess the label is the first success of these steps (``MPCConfig`` defaults;
``Solution.stage`` records the step, ``Solution.solver`` the solver):

1. Only with fatrop (``presolve=True``) and only if the guess's states ``x_1..x_N`` lie in the
   box, fatrop first solves smaller problems from the guess (states and controls only, no slacks):

   a. ``"unbounded"`` (if the guess's controls are strictly inside their bounds): the OCP without
      any bound -- no inequality at all, so fatrop takes plain Newton steps (~3 iterations);
   b. ``"presolve"`` (otherwise, or if (a) was not accepted): the OCP without the state bounds.

   A solution whose predicted states ``x_1..x_N`` lie in the box (and in (a) whose controls lie
   strictly inside their bounds) is, with zero slacks, a KKT point of the full OCP (the dropped
   constraints are inactive; the slack bounds carry the penalty's gradient ``rho1``) and a local
   minimum of it (near it the full objective equals the reduced one): it is the label.  This is
   the common case: (a) gives ~97% of the labels of closed-loop states and ~64% of those of
   random states inside the box, (b) another ~12% of the latter.
2. ``"full"`` -- the main solver (``solver``, fatrop by default) solves the full OCP from the guess.
   For fatrop the guess is first moved into the interior of the variable bounds and the objective
   multiplied by ``min(1, 100 / max|grad J|)`` at that point -- exactly what IPOPT does to a starting
   point by default (``bound_push``, ``bound_frac``, gradient-based ``nlp_scaling_method``) -- so
   that fatrop starts where IPOPT starts, takes IPOPT's iterates, and reaches IPOPT's local
   minimum.  With fatrop and ``refine=True`` (default) it first stops at ``refine_tol`` (1e-3) and
   step 3 finishes: near a solution fatrop's Riccati factorisation loses precision where a state
   sits at its bound with a zero slack -- two active constraints at a tiny barrier parameter --
   and it often stalls there (on ~1 in 30 random inside states and ~1 in 2 outside ones: those
   labels then took IPOPT's polish, 5 ms, or its fallback, 15-25 ms; the refine step takes ~0.5
   ms, about what fatrop's last iterations take where it does converge).  Only if it does not
   get to ``refine_tol``
   within ``refine_max_iter`` iterations does it solve the full OCP again to ``fatrop_tol``, as
   without refine: a longer path is one where fatrop's inertia corrections or line searches
   departed from IPOPT's, and then the local minimum it reaches is more often another one.
3. ``"refine"`` -- only with fatrop and ``refine=True``, from fatrop's point at ``refine_tol`` (or
   where it stalled, see step 4).  That point tells which constraints are active: a coordinate of
   ``x_k`` (k = 1..N) is *violated* where its slack exceeds the slack's bound multiplier (or
   ``REFINE_SLACK``) and ``x_k`` is outside the box, otherwise *held* by its bound.  fatrop solves the *refine OCP* from there:
   states and controls only (no slacks), the held coordinates' bounds as hard inequalities, the
   violated ones' penalty ``rho2 * s^2 + rho1 * s`` with ``s`` the violation (and no bound).  Its
   solution is the label if it is a KKT point of the full OCP: each violated coordinate ends
   outside its bound, and each held one's multiplier is at most ``rho1`` (then its slack is zero
   and the slack's multiplier, ``rho1`` minus that one, is non-negative).  Where the test fails the
   offending coordinates switch sides and the refine OCP is solved again (at most
   ``REFINE_ROUNDS`` times).  IPOPT and fatrop relax every bound by ``BOUND_RELAX * max(1, |b|)``;
   the refine OCP places the bounds and the violations where that puts them in the full OCP (see
   ``_build``): its first controls then differ from IPOPT's by ~1e-9 (median; ~1e-7 with the
   bounds where the box is).  Held bounds are not a
   degenerate pair of constraints, so fatrop converges in ~5 iterations, each cheaper than one on
   the full OCP (2 controls per stage instead of 6).
4. ``"polish"`` -- only with fatrop (``polish=True``): if fatrop stalled at an "acceptable" point of
   the full OCP (its KKT error stayed below 1e-6 but above ``fatrop_tol`` for 3 iterations: its
   factorisation ran out of precision near the solution) and the refine step from there failed
   (or is off), or the refine step from the point at ``refine_tol`` failed, IPOPT finishes from
   fatrop's point and multipliers (a warm start with IPOPT's warm-start options) to IPOPT's
   tolerance: it converges to the local minimum near that point.
5. ``"fallback"`` -- if that fails too, ``fallback`` (IPOPT by default) solves the full OCP from
   the guess itself.

Tolerances.  IPOPT (and sqpmethod) use ``tol`` (default 1e-10), and so does fatrop on the refine
OCP (step 3), which is well conditioned.  Elsewhere fatrop uses ``fatrop_tol`` (default 1e-9 on its
scaled KKT conditions; the label rule asks for 1e-8; at 1e-10 it would stall more often on the full OCP)
and at most ``min(max_iter, fatrop_max_iter)`` iterations: past 50 it seldom converges, while
IPOPT from the same guess does.  How the first
controls compare with IPOPT's is measured by ``benchmarks/teacher.py`` and tested in
``tests/teacher``: they agree to 1e-6 except on ~0.5% of random states, where the two solvers
reach different local minima or IPOPT's own answer moves by more than 1e-6 between its
tolerances 1e-9 and 1e-10 (IPOPT started with ``mu_init=0.05`` instead of 0.1 reaches a
different local minimum about as often).

With several guesses, each is solved and the successful solution of lowest cost is kept (ties go
to the earlier guess).  The problem is non-convex, so this choice is part of the teacher's
definition: two solvers started from the same guesses may still reach different local minima.

The problem's functions (and the guesses) are compiled to C once per problem and cached on disk
(``jit``, see :mod:`ampc.teacher.jit`); without a C compiler CasADi's virtual machine evaluates
the same expressions.  A teacher whose libraries are not cached yet labels on the virtual machine
while they compile in the background, and switches to them between two solves (or at
:meth:`MPCTeacher.wait_compiled`): the labels are the same bit for bit, only faster after.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import casadi as ca
import numpy as np
import scipy.linalg

from ampc.ocp import OCP
from ampc.plants import Plant
from ampc.teacher import jit as _jit
from ampc.parallel.watchdog import watch
from ampc.teacher.base import (
    NON_FINITE,
    Labels,
    SharedTeacher,
    TeacherError,
    non_finite_status,
    step_non_finite_status,
)
from ampc.teacher.config import (  # noqa: F401 (re-exported: the settings and the solve sequence's constants)
    FATROP_ACCEPTABLE,
    FULL_FATROP_OPTIONS,
    GUESSES,
    LABEL_TIME_LIMIT_FACTOR,
    POLISH_IPOPT_OPTIONS,
    PRESOLVE_FATROP_OPTIONS,
    REFINE_ROUNDS,
    SOLVERS,
    MPCConfig,
    SolverName,
)
from ampc.teacher.problem import (  # noqa: F401 (re-exported: the construction's constants)
    BOUND_RELAX,
    NLP,
    REFINE_FATROP_OPTIONS,
    REFINE_SLACK,
    SCALING_MAX_GRADIENT,
    TeacherProblem,
    pushed_bounds,
)

@dataclass(frozen=True)
class Solution:
    """One MPC solve: the first control, how the solve went, and the predicted trajectory.

    ``stage`` is the step of the module docstring that produced it: ``"unbounded"``,
    ``"presolve"``, ``"full"``, ``"refine"``, ``"polish"`` or ``"fallback"``.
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


def _with_sensitivities_key(key: str) -> str:
    """The fingerprint of a teacher of fingerprint ``key`` that also labels with sensitivities."""
    import hashlib

    return hashlib.sha256(f"{key}|sensitivities".encode()).hexdigest()


def lqr(plant: Plant, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR of the linearisation at the origin: gain K (u = -K x) and Riccati matrix P."""
    a, b = plant.linearise()
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    return k, p


#: Solver options that act when the solver runs and play no part in the C source of its NLP
#: functions (the library is loaded with the run's own options): left out of the library's cache
#: key, so teachers differing only in tolerances, iteration or time limits share one library.
_RUNTIME_OPTIONS = frozenset({"tol", "max_iter", "max_wall_time", "regularity_check", "print_level", "sb", "tol_pr", "tol_du",
                              "print_time", "print_header", "print_iteration", "print_status"})


def _library_options(options: dict) -> dict:
    """``options`` without the :data:`_RUNTIME_OPTIONS` (at the top level and in the solver's own dict)."""
    out = {k: v for k, v in options.items() if k not in _RUNTIME_OPTIONS}
    for inner in ("fatrop", "ipopt"):
        if isinstance(out.get(inner), dict):
            out[inner] = {k: v for k, v in out[inner].items() if k not in _RUNTIME_OPTIONS}
    return out


class _ModelNonFinite(Exception):
    """A fatrop solve met a NaN or inf in the model's evaluation (its ``regularity_check``)."""


def _fatrop(buf: _jit.Buffered) -> None:
    """Run the fatrop solve ``buf``; a non-finite evaluation raises :class:`_ModelNonFinite`."""
    try:
        buf()
    except RuntimeError as exc:
        text = str(exc)
        if "nan detected" in text.lower() or "inf detected" in text.lower():
            raise _ModelNonFinite(text.strip().splitlines()[-1]) from None
        raise


def _as_ocp(problem: OCP | Plant) -> OCP:
    """``problem`` if it is an OCP, else a plant's default OCP."""
    if isinstance(problem, OCP):
        return problem
    if isinstance(problem, Plant):
        return OCP(problem)
    raise TeacherError(f"an MPCTeacher needs an ampc.ocp.OCP or an ampc.plants.Plant, got a {type(problem).__name__}")


class MPCTeacher(SharedTeacher):
    """ampc's MPC on an OCP as a teacher: ``label(states)`` and ``solve(x0)``.

    :param problem: the OCP (:class:`ampc.ocp.OCP`: what is optimised), or a plant for its
        default OCP, ``OCP(plant)``.
    :param config: how it is solved (every default: :class:`MPCConfig`).
    :param sensitivities: also compute each label's sensitivities ``du0*/dx0`` and ``du0*/dp``
        (:mod:`ampc.teacher.sensitivity`; the fields ``jacobian_state``, ``jacobian_param`` and
        ``sensitivity_degenerate`` of :class:`Labels`); off by default (they cost more than most
        labels' solves).
    """

    def __init__(self, problem: OCP | Plant, config: MPCConfig | None = None, *, sensitivities: bool = False) -> None:
        self.config = config = config or MPCConfig()
        self.sensitivities = bool(sensitivities)
        self._recipe = ((problem, config), {"sensitivities": True} if sensitivities else {})
        self._sensitivity = None
        self.ocp = ocp = _as_ocp(problem)
        #: the plant whose states are labelled: the OCP's plant, or with an input-rate term that
        #: plant with its previous control as more states (``ocp.label_plant``)
        self.plant = ocp.label_plant
        self.name = f"mpc-{config.solver}"
        self.q, self.r, self.P = ocp.Q, ocp.R, ocp.P
        # u = -K x on the labelled states (the previous controls, if any, get zero gain)
        self.K = np.hstack([ocp.lqr_gain, np.zeros((ocp.nu, self.plant.nx - ocp.nx))])
        self._build()

    @staticmethod
    def _key(ocp: OCP, config: MPCConfig) -> str:
        import hashlib

        # The text keeps the form it had when MPCConfig also carried the OCP's horizon and slack
        # weights (the weights themselves are in the OCP's fingerprint), so that data sets and
        # caches labelled before stay valid; ``jit`` changes no label and is left out.
        cfg = dataclasses.replace(config, jit=None)
        solve = ", ".join(f"{f.name}={getattr(cfg, f.name)!r}" for f in dataclasses.fields(cfg) if f.repr)
        text = (f"MPCConfig(horizon={ocp.horizon!r}, q=None, r=None, slack_quadratic={ocp.slack_quadratic!r}, "
                f"slack_linear={ocp.slack_linear!r}, {solve})")
        seq = "|sequence" if config.sequence else ""  # only when set: other fingerprints unchanged
        return hashlib.sha256(f"{ocp.fingerprint}|{text}{seq}".encode()).hexdigest()

    def fingerprint(self) -> str:
        """Digest of the OCP and the solver settings: equal fingerprints, equal label maps."""
        key = self._key(self.ocp, self.config)
        return _with_sensitivities_key(key) if self.sensitivities else key

    def with_sensitivities(self) -> "MPCTeacher":
        """This teacher, labelling with sensitivities (it shares this one's solvers)."""
        if self.sensitivities:
            return self
        other = object.__new__(type(self))  # not copy.copy: a SharedTeacher pickles as its cached instance
        other.__dict__.update(self.__dict__)
        other.sensitivities = True
        other._recipe = (self._recipe[0], {**self._recipe[1], "sensitivities": True})
        return other

    def sensitivity(self, x0: Sequence[float], solution: Solution, params: Sequence[float] | None = None):
        """The :class:`ampc.teacher.sensitivity.Sensitivity` of ``solution`` (a solve from ``x0``)."""
        from ampc.teacher.sensitivity import KKTSensitivity

        if self._sensitivity is None:
            prob = self.problem
            self._sensitivity = KKTSensitivity(prob.full, prob.nx, prob.n_params, prob.u_index[0],
                                               jit=self.config.jit, name=self.plant.name)
            # _full_vector's function into preallocated arrays (a call with DMs costs more than
            # the sensitivity's own systems)
            self._sensitivity_vector = _jit.Buffered(prob.vector)
        x0 = np.asarray(x0, dtype=float).reshape(self.plant.nx)
        par = self._params(params, 1)[0]
        vector = self._sensitivity_vector
        vector.args[0][:], vector.args[1][:] = np.ravel(solution.states), np.ravel(solution.controls)
        vector.args[2][:] = par
        return self._sensitivity(vector()[0].copy(), x0, par)

    @classmethod
    def shared(cls, problem: OCP | Plant, config: MPCConfig | None = None, *,
               sensitivities: bool = False) -> "MPCTeacher":
        """This process's teacher of ``(problem, config)``: built on first use, then reused."""
        from ampc.teacher.base import _TEACHERS

        config = config or MPCConfig()
        ocp = _as_ocp(problem)
        key = cls._key(ocp, config)
        if sensitivities:
            key = _with_sensitivities_key(key)
        if key not in _TEACHERS:
            _TEACHERS[key] = cls(ocp, config, sensitivities=sensitivities)
        return _TEACHERS[key]

    def describe(self) -> dict:
        return {"kind": "mpc", "name": self.name, "ocp": self.ocp.describe(),
                "solver": {k: v for k, v in dataclasses.asdict(self.config).items() if k != "sequence" or v}}

    def closed_loop_cost(self, states: np.ndarray, controls: np.ndarray, params: np.ndarray | None = None) -> np.ndarray:
        """Closed-loop cost per episode under the OCP's stage cost (``params``: one row per
        episode, default the nominal values)."""
        return self.ocp.closed_loop_cost(states, controls, params)

    # ------------------------------------------------------------------ problem
    def _build(self) -> None:
        cfg, ocp = self.config, self.ocp
        prob = self.problem = TeacherProblem(ocp, cfg, ocp.lqr_gain)
        self._full, self._bounds_free, self._refined = prob.full, prob.bounds_free, prob.refined
        self._cost, self._sigma = prob.cost, prob.sigma
        self._guess = dict(prob.guesses)
        # the fast teacher's steps 1 and 3 assume the default OCP's form (see the module docstring)
        self._presolve = cfg.presolve and cfg.solver == "fatrop" and prob.bounds_free is not None
        self._refine = cfg.refine and cfg.solver == "fatrop" and prob.refined is not None
        if self._refine:
            self._refine_start = prob.refine_start
            self._r_ineq, self._r_low_t, self._r_high_t = prob.r_ineq, prob.r_low_t, prob.r_high_t
            self._r_low_v, self._r_high_v = prob.r_low_v, prob.r_high_v
        if self._presolve or self._refine:  # the refine step's test reads the later states too
            self._later, self._low_t, self._high_t = prob.later, prob.low_t, prob.high_t
        self._u_low, self._u_high = prob.u_low, prob.u_high
        guesses = [f for pair in self._guess.values() for f in pair if f is not None]
        if self._refine:
            guesses.append(self._refine_start)

        # Main solver and IPOPT's fallback and polish (compiled when jit allows: IPOPT's ~45
        # iterations of a fallback take ~16% less time with the compiled functions, same numbers);
        # a sqpmethod fallback runs on CasADi's VM.  With jit=None a library missing from the cache
        # compiles in the background while the teacher labels on CasADi's VM (the same numbers).
        self._polish = cfg.polish and cfg.solver == "fatrop"
        self.compiled = False
        self._ipopt_library: str | None = None
        self._compiling: tuple[_jit.Compiles, list[int], list] | None = None
        self._interpreted = (dict(self._guess), self._refine_start if self._refine else None)
        use_jit = cfg.jit is not False and (_jit.find_compiler() is not None or cfg.jit)
        if use_jit:
            self._build_compiled(cfg.solver, guesses)
        else:
            self._install(None)

    def _main_problems(self) -> list[NLP]:
        """The NLPs the main solver solves: the full OCP, then the presolve's and refine's."""
        return ([self._full] + ([self._bounds_free] if self._presolve else [])
                + ([self._refined] if self._refine else []))

    def _kind(self, problem: NLP) -> str:
        """``full``, ``free`` or ``refine``: which of the NLPs ``problem`` is."""
        return {id(self._full): "full", id(self._bounds_free): "free"}.get(id(problem), "refine")

    def _nlpsol(self, problem: NLP, solver: str, library: str | None = None,
                kind: str | None = None) -> ca.Function:
        """``solver`` on ``problem`` (from its compiled ``library`` if given); ``kind`` as in
        :meth:`_solver_options` (default: the problem's own)."""
        kind = kind or self._kind(problem)
        name = f"mpc_{solver}_{kind}"
        if solver == "polish":
            opts = self._solver_options("ipopt", problem.equality)
            opts["ipopt"].update(POLISH_IPOPT_OPTIONS)
            solver = "ipopt"
        else:
            opts = self._solver_options(solver, problem.equality, kind)
        if library is None:
            return ca.nlpsol(name, solver, problem.nlp, opts)
        opts.pop("expand", None)
        return ca.nlpsol(name, solver, library, opts)

    def _build_compiled(self, solver: str, guesses: list[ca.Function]) -> None:
        """The solvers, from the libraries of the main solver's NLP functions, IPOPT's on the full
        OCP (for the fallback and the polish) and the guesses, compiled once and cached on disk.

        One library per NLP and solver and one for the guesses, so that teachers differing only in
        their guesses share the (larger) NLP libraries.  The sources of the libraries missing from
        the cache are generated here; ``jit=True`` waits for their compile, ``jit=None`` installs
        the solvers on CasADi's VM (and generates the sources from them) and leaves the compile
        running (:meth:`_switch_if_compiled` loads the libraries when it has ended)."""
        problems = self._main_problems()
        # Each library is keyed by what its C source is generated from (the serialized NLP or
        # functions, and the nlpsol options), so a cached one loads without generating the source.
        jobs = []
        for problem in problems:
            nlp = problem.nlp
            oracle = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
            options = _library_options(self._solver_options(solver, problem.equality, self._kind(problem)))
            jobs.append((["nlp", solver, repr(options), oracle.serialize()],
                         lambda problem=problem: [_jit.nlp_source(problem.solvers.get(solver)
                                                                  or self._nlpsol(problem, solver))]))
        # IPOPT's functions of the full OCP, for the fallback and the polish (one library for both:
        # the functions do not depend on IPOPT's own options, the "ipopt" dict)
        if self._uses_ipopt_library(solver):
            nlp = self._full.nlp
            oracle = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
            options = {k: v for k, v in self._solver_options("ipopt", self._full.equality).items() if k != "ipopt"}
            # from the fallback's or the polish's nlpsol where installed: the functions are the same
            installed = "ipopt" if self.config.fallback == "ipopt" else "polish"
            jobs.append((["nlp", "ipopt", repr(options), oracle.serialize()],
                         lambda: [_jit.nlp_source(self._full.solvers.get(installed)
                                                  or self._nlpsol(self._full, "ipopt"))]))
        jobs.append((["functions", *(g.serialize() for g in guesses)],
                     lambda: [_jit.function_source(guesses, "guesses")]))
        tag = f"{self.plant.name}_{self.config.solver}"
        paths = [_jit.library_path(tag, key) for key, _ in jobs]
        missing = [i for i, path in enumerate(paths) if path is None or not path.is_file()]
        if not missing:
            self._install(paths)
            return
        if not self.config.jit:
            self._install(None)  # label on the VM meanwhile
        generated = [(tag, jobs[i][0], _jit.generate(jobs[i][1])) for i in missing]
        shortfall = _jit.memory_shortfall(generated)
        if shortfall is not None:  # refused before it starts (a compiler that runs out is killed, after minutes)
            warnings.warn(f"ampc: {shortfall}: labelling on CasADi's virtual machine instead (the same labels, "
                          "slower); a shorter horizon makes the problem smaller, [mpc] jit = false skips the "
                          "compile", stacklevel=4)
            if self.config.jit:
                self._install(None)
            return
        # the compilers run in parallel, as many as the cores and the memory allow
        compiles = _jit.Compiles(generated)
        self._compiling = (compiles, missing, paths)
        if self.config.jit:
            self._install(self._compiled_libraries(compiles.result()))

    def _uses_ipopt_library(self, solver: str) -> bool:
        """Whether IPOPT's compiled functions of the full OCP are built (fallback or polish)."""
        return solver != "ipopt" and (self.config.fallback == "ipopt" or self._polish)

    def _compiled_libraries(self, compiled: list | None) -> list | None:
        """Every library's path once the compile in flight has ended with ``compiled`` (its
        result), or ``None`` (a warning where ``jit=True``) if one failed."""
        compiles, missing, paths = self._compiling
        self._compiling = None
        paths = list(paths)
        for i, path in zip(missing, compiled or [None] * len(missing)):
            paths[i] = path
        if any(path is None for path in paths):
            if self.config.jit:
                warnings.warn("ampc: jit=True but the MPC functions could not be compiled", stacklevel=5)
            return None
        return paths

    def _install(self, libraries: list | None) -> None:
        """The solvers and the guesses: from the compiled ``libraries`` (in
        :meth:`_build_compiled`'s order), or on CasADi's VM where ``None`` (or not loadable)."""
        cfg, solver = self.config, self.config.solver
        problems = self._main_problems()
        guesses, refine_start = self._interpreted
        self.compiled, self._ipopt_library = False, None
        if libraries is not None:
            try:
                loaded = [self._nlpsol(problem, solver, str(lib)) for problem, lib in zip(problems, libraries)]
                guess = {name: tuple(None if g is None else ca.external(g.name(), str(libraries[-1])) for g in pair)
                         for name, pair in guesses.items()}
                loose = self._nlpsol(self._full, solver, str(libraries[0]), kind="loose") if self._refine else None
                if self._refine:
                    refine_start = ca.external(refine_start.name(), str(libraries[-1]))
            except RuntimeError as exc:  # e.g. a library from an incompatible machine in a shared cache
                warnings.warn(f"ampc: cannot load the compiled MPC functions ({exc}); using CasADi's "
                              "virtual machine instead.", stacklevel=4)
                libraries = None
        if libraries is None:
            loaded = [self._nlpsol(problem, solver) for problem in problems]
            guess = guesses
            loose = self._nlpsol(self._full, solver, kind="loose") if self._refine else None
        else:
            self.compiled, self.libraries = True, libraries
            if self._uses_ipopt_library(solver):
                self._ipopt_library = str(libraries[-2])
        for problem, nlpsol in zip(problems, loaded):
            problem.solvers[solver] = nlpsol
        self._guess = guess
        if self._refine:
            self._loose, self._refine_start = loose, refine_start
        if cfg.fallback is not None and cfg.fallback != solver:
            library = self._ipopt_library if cfg.fallback == "ipopt" else None
            self._full.solvers[cfg.fallback] = self._nlpsol(self._full, cfg.fallback, library)
        if self._polish:
            self._full.solvers["polish"] = self._nlpsol(self._full, "polish", self._ipopt_library)
        self._buffers()

    def _switch_if_compiled(self) -> None:
        """Once a compile left running by the build has ended, its libraries replace CasADi's VM
        (between two solves; the same numbers)."""
        if self._compiling is not None and self._compiling[0].done():
            self._finish_compile(self._compiling[0].result())

    def _finish_compile(self, compiled: list) -> None:
        """Install the libraries of the compile that ended with ``compiled`` (the VM stays where one failed)."""
        libraries = self._compiled_libraries(compiled)
        if libraries is not None:
            self._install(libraries)

    @property
    def compiling(self) -> "_jit.Compiles | None":
        """The compile of this teacher's libraries still in flight (``None``: none is)."""
        return None if self._compiling is None else self._compiling[0]

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """Wait (at most ``timeout`` seconds) for a compile left running by the build, and label
        with its libraries from then on; whether the teacher is compiled now."""
        if self._compiling is not None:
            compiled = self._compiling[0].result(timeout)
            if compiled is not None:
                self._finish_compile(compiled)
        return self.compiled

    def _solver_options(self, solver: str, equality: list[bool], kind: str = "full") -> dict:
        """nlpsol options of ``solver`` on the ``kind`` of NLP: ``full`` (to ``fatrop_tol``),
        ``loose`` (the full OCP to ``refine_tol``, step 2 before the refine), ``free`` (step 1) or
        ``refine`` (step 3)."""
        cfg = self.config
        opts: dict = {"print_time": False, "expand": True}
        if solver == "ipopt":
            opts["ipopt"] = {"print_level": 0, "sb": "yes", "tol": cfg.tol, "max_iter": cfg.max_iter,
                             "max_wall_time": cfg.time_limit}
        elif solver == "fatrop":
            # a NaN or inf in an evaluation is an error fatrop sees (a rejected step), not a value:
            # on a NaN Hessian fatrop otherwise never returns (a model NaN for |pos| > 0.8 hung it)
            opts.update(structure_detection="auto", equality=equality, regularity_check=True,
                        show_eval_warnings=False)
            loose = kind == "loose"
            # the refine OCP is well conditioned: fatrop gets to IPOPT's tolerance there (at 1e-9
            # the first control of an ill-conditioned state can still move by ~1e-5)
            tol = {"loose": cfg.refine_tol, "refine": cfg.tol}.get(kind, cfg.fatrop_tol)
            opts["fatrop"] = {"print_level": 0, "tol": tol,
                              "max_iter": min(cfg.max_iter, cfg.fatrop_max_iter,
                                              cfg.refine_max_iter if loose else cfg.fatrop_max_iter),
                              **{"free": PRESOLVE_FATROP_OPTIONS, "refine": REFINE_FATROP_OPTIONS}.get(
                                  kind, FULL_FATROP_OPTIONS)}
        else:  # sqpmethod + qrqp
            opts.update(
                qpsol="qrqp",
                qpsol_options={"print_iter": False, "print_header": False, "error_on_fail": False},
                print_header=False, print_iteration=False, print_status=False,
                tol_pr=cfg.tol, tol_du=cfg.tol, max_iter=cfg.max_iter,
            )
        return opts

    def _buffers(self) -> None:
        """FunctionBuffers of the guesses and of fatrop's NLPs: one evaluation from Python
        costs ~10 us less than a ``Function.call`` with DMs, and the stats come with it."""
        self._gbuf = {name: (None if free is None else _jit.Buffered(free), _jit.Buffered(full))
                      for name, (free, full) in self._guess.items()}
        self._main = _jit.Buffered(self._full.solvers[self.config.solver], self._full.bounds())
        self._lmain = _jit.Buffered(self._loose, self._full.bounds()) if self._refine else None
        self._pre = self._unb = None
        if self._presolve:
            fatrop, bounds = self._bounds_free.solvers[self.config.solver], self._bounds_free.bounds()
            self._pre = _jit.Buffered(fatrop, bounds)
            # the same NLP with infinite control bounds: no inequality at all (step 1a)
            self._unb = _jit.Buffered(fatrop, bounds[:2] + [np.full_like(bounds[2], -np.inf),
                                                        np.full_like(bounds[3], np.inf)] + bounds[4:])
        if self._refine:
            self._ref = _jit.Buffered(self._refined.solvers[self.config.solver], self._refined.bounds())
            self._ref_start = _jit.Buffered(self._refine_start)

    def _solve_guarded(self, x0: np.ndarray, guess: str, par: np.ndarray) -> Solution:
        """:meth:`_solve_from`; a model evaluation that is not finite ends it as a failed label."""
        try:
            return self._solve_from(x0, guess, par)
        except _ModelNonFinite:  # the model, at an iterate of the solve: the plant's fault
            # the error left fatrop in a state whose later solves may never return: fresh solvers
            self._fresh_fatrop()
            return self._failed(f"{NON_FINITE}:{self.plant.name}:model")

    def _fresh_fatrop(self) -> None:
        """The main solver's nlpsols built again (after an error escaped fatrop, its later solves
        of other states could hang: measured on a plant NaN for |pos| > 0.8)."""
        cfg = self.config
        libraries = getattr(self, "libraries", None) if self.compiled else None
        for i, problem in enumerate(self._main_problems()):
            problem.solvers[cfg.solver] = self._nlpsol(problem, cfg.solver, None if libraries is None else str(libraries[i]))
        if self._refine:
            self._loose = self._nlpsol(self._full, cfg.solver, None if libraries is None else str(libraries[0]),
                                       kind="loose")
        self._buffers()

    def _solve_from(self, x0: np.ndarray, guess: str, par: np.ndarray) -> Solution:
        cfg = self.config
        free, full = self._gbuf[guess]
        attempts = []
        if self._presolve:
            free.args[0][:], free.args[1][:] = x0, par
            w1, p0, inside, unsaturated = free()
            if inside[0]:
                if unsaturated[0]:
                    first = self._solve_bounds_free(p0, w1, unbounded=True)
                    if first.success:
                        return first
                    attempts.append(first)
                first = self._solve_bounds_free(p0, w1)
                if first.success:
                    return first if not attempts else self._merged(first, attempts)
                attempts.append(first)
        full.args[0][:], full.args[1][:] = x0, par
        w0_main, p, w0, p1 = full()
        if not (np.isfinite(w0).all() and np.isfinite(p).all()):
            # the model is not finite along the guess: fatrop started there never returns (a NaN
            # Hessian at its first iterate), IPOPT wanders; the label fails at once, naming the plant
            states, controls = self.problem.trajectory(np.asarray(w0))
            k = int(np.flatnonzero(~np.isfinite(states).all(axis=1))[0]) if not np.isfinite(states).all() else 0
            status = (step_non_finite_status(self.plant, states[k - 1], controls[k - 1], states[k]) if k > 0
                      else non_finite_status(self.plant, states))
            return self._failed(status or f"{NON_FINITE}:{self.plant.name}:model", states)
        sol = self._solve_main(x0, w0_main, p, attempts)
        if not sol.success and cfg.fallback in self._full.solvers and cfg.fallback != cfg.solver:
            again = self._solve_with(cfg.fallback, ca.DM(p1), ca.DM(w0), stage="fallback")
            attempts.append(again)
            if again.success:
                sol = again
        return self._merged(sol, attempts) if len(attempts) > 1 else sol

    def _solve_main(self, x0: np.ndarray, w_start: np.ndarray, p: np.ndarray, attempts: list[Solution]) -> Solution:
        """Steps 2-4 of the module docstring from ``w_start`` (``p`` = (x0, sigma)): the main
        solver on the full OCP, then (fatrop) the refine step or the polish.  Every solve is
        appended to ``attempts``; returns the label, or the main solver's failed solution."""
        if self._refine:
            loose, _ = self._run_main(self._lmain, w_start, p)
            if loose.success:  # within refine_tol, after at most refine_max_iter iterations
                loose = Solution(**{**loose.__dict__, "success": False, "status": f"{self.config.solver}:not_refined"})
                attempts.append(loose)
                finished = self._finish_from(x0, self._lmain, p, attempts)
                return finished if finished is not None else loose
            # A longer path is one where fatrop's inertia corrections or line searches departed
            # from IPOPT's: the full OCP to fatrop_tol decides, as without refine (where fatrop
            # often stalls on such paths and leaves the label to IPOPT).
            attempts.append(loose)
        sol, stats = self._run_main(self._main, w_start, p)
        attempts.append(sol)
        if (not sol.success and (self._polish or self._refine)
                and stats["fatrop"]["return_flag"] == FATROP_ACCEPTABLE):  # stalled near a solution
            finished = self._finish_from(x0, self._main, p, attempts)
            if finished is not None:
                return finished
        return sol

    def _finish_from(self, x0: np.ndarray, buf: _jit.Buffered, p: np.ndarray, attempts: list[Solution]) -> Solution | None:
        """Steps 3-4 from the point of the fatrop solve ``buf``: the refine step, else the polish.
        The label, or ``None`` if both failed (each solve is appended to ``attempts``)."""
        if self._refine:
            refined = self._solve_refine(x0, buf.res[0], buf.res[3], p[len(x0):-1])
            attempts.append(refined)
            if refined.success:
                return refined
        return self._polish_from(x0, buf, p, attempts)

    def _run_main(self, buf: _jit.Buffered, w_start: np.ndarray, p: np.ndarray) -> tuple[Solution, dict]:
        """The main solver ``buf`` on the full OCP from ``w_start``; its Solution and stats."""
        buf.args[0][:], buf.args[1][:] = w_start, p
        start = time.perf_counter()
        _fatrop(buf)
        elapsed = time.perf_counter() - start
        stats = buf.buf.stats()
        return self._full_solution(self.config.solver, buf.res[0].copy(), buf.res[1][0] / p[-1], stats,
                                   elapsed, "full"), stats

    def _polish_from(self, x0: np.ndarray, buf: _jit.Buffered, p: np.ndarray, attempts: list[Solution]) -> Solution | None:
        """Step 4: IPOPT from the point and multipliers of the fatrop solve ``buf``; the label, or
        ``None`` if it failed too (it is appended to ``attempts`` either way)."""
        if not self._polish:
            return None
        # fatrop's multipliers are those of the objective scaled by sigma; IPOPT's of the unscaled one
        lam = (ca.DM(buf.res[3] / p[-1]), ca.DM(buf.res[4] / p[-1]))
        again = self._solve_with("polish", ca.DM(np.append(p[:-1], 1.0)), ca.DM(buf.res[0]), stage="polish", lam=lam)
        attempts.append(again)
        return again if again.success else None

    def _solve_refine(self, x0: np.ndarray, w: np.ndarray, lam_x: np.ndarray, par: np.ndarray) -> Solution:
        """Step 3: the refine OCP from the full OCP's point ``w`` (bound multipliers ``lam_x``),
        the OCP's parameters ``par``.

        Success only if the result is a KKT point of the full OCP: every coordinate taken as
        violated ends beyond its (relaxed) bound, and every other coordinate's bound multiplier is
        at most ``slack_linear`` (then the slack is zero, its own multiplier ``slack_linear`` minus
        that one).  Otherwise the coordinates that broke the test switch sides and it solves again,
        at most ``REFINE_ROUNDS`` times.
        """
        cfg, nx = self.config, self.plant.nx
        begin = self._ref_start
        begin.args[0][:], begin.args[1][:], begin.args[2][:], begin.args[3][:] = w, lam_x, x0, par
        w_r, p_r = begin()
        ref = self._ref
        ref.args[0][:], ref.args[1][:] = w_r, p_r
        sigma, m = p_r[nx], len(self._r_low_t)
        high, low = p_r[nx + 1:nx + 1 + m] > 0.5, p_r[nx + 1 + m:nx + 1 + 2 * m] > 0.5
        lbg, ubg = ref.args[4], ref.args[5]
        elapsed, iterations, success = 0.0, 0, False
        for _ in range(REFINE_ROUNDS):
            lbg[self._r_ineq] = np.where(low, -np.inf, self._r_low_t)
            ubg[self._r_ineq] = np.where(high, np.inf, self._r_high_t)
            ref.args[1][nx + 1:nx + 1 + 2 * m] = np.concatenate([high, low])
            start = time.perf_counter()
            _fatrop(ref)
            elapsed += time.perf_counter() - start
            stats = ref.buf.stats()
            iterations += stats["iter_count"]
            if not stats["success"]:
                break
            later, lam = ref.res[0][self._later], ref.res[4][self._r_ineq] / sigma
            wrong_high, wrong_low = high & ~(later >= self._r_high_v), low & ~(later <= self._r_low_v)
            over_high, over_low = lam > self.ocp.slack_linear, lam < -self.ocp.slack_linear
            if not (wrong_high.any() or wrong_low.any() or over_high.any() or over_low.any()):
                success = bool(np.isfinite(ref.res[0]).all())
                break
            high, low = (high & ~wrong_high) | over_high, (low & ~wrong_low) | over_low
        return self._reduced_solution(ref.res[0].copy(), float(ref.res[1][0] / sigma), success, "refine",
                                      iterations, elapsed)

    @staticmethod
    def _merged(sol: Solution, earlier: list[Solution]) -> Solution:
        """``sol`` with the time and iterations of the earlier attempts added (a label's cost)."""
        others = [a for a in earlier if a is not sol]
        return Solution(**{**sol.__dict__,
                           "solve_time_s": sol.solve_time_s + sum(a.solve_time_s for a in others),
                           "iterations": max(sol.iterations, 0) + sum(max(a.iterations, 0) for a in others)})

    def _solve_bounds_free(self, p0: np.ndarray, w1: np.ndarray, unbounded: bool = False) -> Solution:
        """Step 1: the OCP without state bounds (b), or without any bounds (a, ``unbounded``);
        success only if its states stay in the box (and for (a) its controls strictly inside
        their bounds)."""
        pre = self._unb if unbounded else self._pre
        pre.args[0][:], pre.args[1][:] = w1, p0
        start = time.perf_counter()
        _fatrop(pre)
        elapsed = time.perf_counter() - start
        stats = pre.buf.stats()
        w = pre.res[0].copy()
        cost = float(pre.res[1][0])
        # x_1..x_N in the box; NaN fails the comparison, so a non-finite trajectory never passes
        later = w[self._later]
        success = stats["success"] and cost == cost and bool(((later >= self._low_t) & (later <= self._high_t)).all())
        nx, n = self.plant.nx, self.ocp.horizon
        if unbounded and success:
            u = w[: n * (nx + self.plant.nu)].reshape(n, -1)[:, nx:]
            success = bool(((u > self._u_low) & (u < self._u_high)).all())
        return self._reduced_solution(w, cost, success, "unbounded" if unbounded else "presolve",
                                      stats["iter_count"], elapsed)

    def _reduced_solution(self, w: np.ndarray, cost: float, success: bool, stage: str, iterations: int,
                          elapsed: float) -> Solution:
        """The Solution of a point ``w`` of the reduced problems (stages (x_k, u_k), then x_N)."""
        nx, n, stride = self.plant.nx, self.ocp.horizon, self.plant.nx + self.plant.nu
        body = w[: n * stride].reshape(n, stride)
        states = np.concatenate([body[:, :nx], w[None, n * stride :]])
        return Solution(
            control=np.minimum(np.maximum(body[0, nx:], self._u_low), self._u_high), success=success,
            status="ok" if success else f"{self.config.solver}:{stage}",
            iterations=int(iterations), solve_time_s=elapsed, cost=cost,
            solver=self.config.solver, states=states, controls=body[:, nx:], stage=stage,
        )

    def _solve_with(self, solver: str, p: ca.DM, w0: ca.DM, stage: str = "full",
                    lam: tuple[ca.DM, ca.DM] | None = None) -> Solution:
        """The full OCP by ``solver`` from ``w0``; ``p`` = (x0, objective scaling), ``lam`` initial
        multipliers.  ``solver`` ``"polish"`` is IPOPT with the warm-start options, ``"ipopt_mu_*"``
        IPOPT with a small ``mu_init`` (:meth:`resolve_from`)."""
        prob = self._full
        nlpsol = prob.solvers[solver]
        lam_x0, lam_g0 = lam if lam is not None else (prob.lam_x0, prob.lam_g0)
        start = time.perf_counter()
        out = nlpsol.call([w0, p, prob.lbx, prob.ubx, prob.lbg, prob.ubg, lam_x0, lam_g0])
        elapsed = time.perf_counter() - start
        stats = nlpsol.stats()
        name = "ipopt" if solver == "polish" or solver.startswith("ipopt_") else solver
        return self._full_solution(name, np.array(out[0].nonzeros()),
                                   out[1].nonzeros()[0] / p.nonzeros()[-1], stats, elapsed, stage)

    def _full_solution(self, solver: str, w: np.ndarray, cost: float, stats: dict, elapsed: float,
                       stage: str) -> Solution:
        finite = bool(np.isfinite(w).all() and np.isfinite(cost))
        success = bool(stats.get("success", False)) and finite
        raw = stats.get("return_status", "unknown")
        status = "ok" if success else f"{solver}:{raw if finite else 'non_finite'}"
        nu = self.plant.nu
        states, controls = self.problem.trajectory(w)
        control = np.minimum(np.maximum(controls[0], self._u_low), self._u_high) if finite else np.full(nu, np.nan)
        return Solution(
            control=control, success=success, status=status,
            iterations=int(stats.get("iter_count", -1)), solve_time_s=elapsed, cost=float(cost),
            solver=solver, states=states, controls=controls, stage=stage,
        )

    def resolve_from(self, x0: Sequence[float], solution: Solution, *, solver: str | None = None,
                     mu_init: float | None = None, params: Sequence[float] | None = None) -> Solution:
        """Solve the full OCP again from another solution's trajectory (a local-optimum check).

        Not used for labels (those start from deterministic guesses only); used by tests and
        diagnostics to show that two different labels are two different local minima.

        :param solver: the solver (default: the main one, with its steps 2-4).
        :param mu_init: IPOPT's initial barrier parameter, its start barely moved off the bounds
            (``bound_push`` = ``bound_frac`` = 1e-9).  By default IPOPT starts as from a guess
            (``mu_init`` 0.1, push 1e-2), which can carry it from a shallow local minimum into
            another one; 1e-6 makes the restart a check that the solution is a local minimum.
        :param params: the OCP's parameters (default: their nominal values).
        """
        from ampc.errors import AmpcError

        x0 = np.asarray(x0, dtype=float).reshape(self.plant.nx)
        par = self._params(params, 1)[0]
        w0 = self._full_vector(solution.states, solution.controls, par)
        solver = solver or self.config.solver
        if mu_init is not None:
            if solver != "ipopt" or not mu_init > 0:
                raise AmpcError(f"mu_init applies to solver='ipopt' only and must be positive, got {solver!r}, {mu_init}")
            name = f"ipopt_mu_{mu_init!r}"
            if name not in self._full.solvers:
                opts = self._solver_options("ipopt", self._full.equality)
                opts["ipopt"].update(mu_init=mu_init, bound_push=1e-9, bound_frac=1e-9)
                self._full.solvers[name] = ca.nlpsol("mpc_ipopt_restart", "ipopt", self._full.nlp, opts)
            return self._solve_with(name, ca.DM(self.problem.parameters(x0, par)), ca.DM(w0))
        if solver not in self._full.solvers:
            self._full.solvers[solver] = self._nlpsol(self._full, solver)
        sigma = float(self._sigma(w0, x0, par)) if solver == "fatrop" else 1.0
        if solver == self.config.solver and self._refine:  # the main solver's steps 2-4
            attempts: list[Solution] = []
            sol = self._solve_main(x0, w0, self.problem.parameters(x0, par, sigma), attempts)
            return self._merged(sol, attempts)
        return self._solve_with(solver, ca.DM(self.problem.parameters(x0, par, sigma)), ca.DM(w0))

    def _full_vector(self, states: np.ndarray, controls: np.ndarray, par: np.ndarray) -> np.ndarray:
        """The full OCP's decision vector of a trajectory, slacks at their optimal values."""
        return self.problem.full_vector(states, controls, par)

    def _params(self, params: np.ndarray | Sequence[float] | None, n: int) -> np.ndarray:
        """``params`` as an ``(n, np)`` array (``None``: the OCP's nominal values); else one line."""
        m = self.ocp.n_params
        if params is None:
            return np.tile(self.ocp.nominal_parameters, (n, 1))
        if m == 0:
            if np.size(params):
                raise TeacherError("this OCP declares no parameters, but params were given")
            return np.zeros((n, 0))
        try:
            out = np.asarray(params, dtype=float)
        except (TypeError, ValueError):
            raise TeacherError(f"params must be numbers, got a {type(params).__name__}") from None
        if out.ndim == 1 and out.shape == (m,):
            out = np.tile(out, (n, 1))
        if out.shape != (n, m):
            raise TeacherError(f"params must have shape ({n}, {m}) for {n} states and the parameters "
                               f"{', '.join(self.ocp.parameter_names)}; got {np.shape(params)}")
        if not np.all(np.isfinite(out)):
            raise TeacherError("params must be finite")
        return out

    def cost(self, x0: Sequence[float], states: np.ndarray, controls: np.ndarray,
             params: Sequence[float] | None = None) -> float:
        """The full OCP's objective of a trajectory (slacks at their optimal values)."""
        par = self._params(params, 1)[0]
        return float(self._cost(self._full_vector(states, controls, par), np.asarray(x0, dtype=float), par))

    def solve(self, x0: Sequence[float], params: Sequence[float] | None = None) -> Solution:
        """Solve the MPC from ``x0`` (a state of :attr:`plant`) from every configured guess; keep
        the cheapest success.  ``params``: the OCP's parameters (default: their nominal values)."""
        x0 = np.asarray(x0, dtype=float).reshape(self.plant.nx)
        par = self._params(params, 1)[0]
        bad = non_finite_status(self.plant, x0)
        if bad is not None:  # the plant's (a simulation that diverged): no solver is started on it
            return self._failed(bad)
        self._switch_if_compiled()
        with watch(f"the MPC teacher of {self.plant.name}", x0, self.config.time_limit * LABEL_TIME_LIMIT_FACTOR):
            return self._solve_guesses(x0, par)

    def _failed(self, status: str, states: np.ndarray | None = None) -> Solution:
        """A failed label without a solve (status ``status``)."""
        nx, nu, n = self.plant.nx, self.plant.nu, self.ocp.horizon
        return Solution(control=np.full(nu, np.nan), success=False, status=status, iterations=0, solve_time_s=0.0,
                        cost=float("nan"), solver=self.config.solver,
                        states=np.full((n + 1, nx), np.nan) if states is None else states,
                        controls=np.full((n, nu), np.nan), stage="guess")

    def _solve_guesses(self, x0: np.ndarray, par: np.ndarray) -> Solution:
        if len(self.config.guesses) == 1:
            return self._solve_guarded(x0, self.config.guesses[0], par)
        best: Solution | None = None
        total_time, total_iter = 0.0, 0
        for guess in self.config.guesses:
            sol = self._solve_guarded(x0, guess, par)
            total_time += sol.solve_time_s
            total_iter += max(sol.iterations, 0)
            if best is None or (sol.success and (not best.success or sol.cost < best.cost - 1e-12)):
                best = sol
        assert best is not None
        return Solution(**{**best.__dict__, "solve_time_s": total_time, "iterations": total_iter})

    def label(self, states: np.ndarray, params: np.ndarray | None = None) -> Labels:
        """Label each row of ``states`` (n, nx) with the MPC's first control (sequentially);
        ``params`` (n, np): the OCP's parameters per state (default: their nominal values)."""
        states = np.atleast_2d(np.asarray(states, dtype=float))
        if states.ndim != 2 or states.shape[1] != self.plant.nx:
            raise TeacherError(f"states must have shape (n, {self.plant.nx}) ({', '.join(self.plant.state_names)}); "
                               f"got {states.shape}")
        par = self._params(params, len(states))
        sols = [self.solve(x, p) for x, p in zip(states, par)]
        extra = self._sensitivity_fields(states, par, sols) if self.sensitivities else {}
        return Labels(
            controls=np.array([s.control for s in sols]).reshape(len(sols), self.plant.nu),
            success=np.array([s.success for s in sols], dtype=bool),
            status=np.array([s.status for s in sols], dtype=object),
            iterations=np.array([s.iterations for s in sols], dtype=np.int64),
            solve_time_s=np.array([s.solve_time_s for s in sols], dtype=float),
            cost=np.array([s.cost for s in sols], dtype=float),
            solver=np.array([s.solver for s in sols], dtype=object),
            sequence=self._sequences(sols) if self.config.sequence else None,
            **extra,
        )

    def _sequences(self, sols: list[Solution]) -> np.ndarray:
        """``(n, N, nu)`` the solutions' predicted controls, clipped to the bounds (NaN where a
        solve gave a non-finite point): ``Labels.sequence``, whichever path solved each."""
        n, nu = self.ocp.horizon, self.plant.nu
        out = np.full((len(sols), n, nu), np.nan)
        for i, s in enumerate(sols):
            u = np.asarray(s.controls, dtype=float).reshape(-1, nu)[:n]
            out[i, : len(u)] = np.minimum(np.maximum(u, self._u_low), self._u_high)
        return out

    def _sensitivity_fields(self, states: np.ndarray, par: np.ndarray, sols: list[Solution]) -> dict:
        """The sensitivity fields of :class:`Labels` for these solutions (``nan`` where failed)."""
        n, nu, nx, m = len(sols), self.plant.nu, self.plant.nx, self.ocp.n_params
        jx, jp = np.full((n, nu, nx), np.nan), np.full((n, nu, m), np.nan)
        degenerate = np.zeros(n, dtype=bool)
        for i, (x, p, sol) in enumerate(zip(states, par, sols)):
            if sol.success:
                s = self.sensitivity(x, sol, p)
                jx[i], jp[i], degenerate[i] = s.jacobian_state, s.jacobian_param, s.degenerate
        return {"jacobian_state": jx, "jacobian_param": jp, "sensitivity_degenerate": degenerate}

    def act(self, states: np.ndarray) -> np.ndarray:
        """The controller interface of :mod:`ampc.sim`: controls for a batch of states."""
        return self.label(states).controls
