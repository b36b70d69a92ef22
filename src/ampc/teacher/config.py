"""How the MPC teacher solves: :class:`MPCConfig` and the solve sequence's constants.

What is optimised is the OCP's (:mod:`ampc.ocp`); this module says how :class:`ampc.teacher.mpc.MPCTeacher`
solves it.  It imports nothing of the teacher, so the NLP's construction (:mod:`ampc.teacher.problem`)
and the solvers (:mod:`ampc.teacher.mpc`) both read it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ampc.errors import AmpcError


SolverName = Literal["fatrop", "ipopt", "sqpmethod"]
SOLVERS: tuple[str, ...] = ("fatrop", "ipopt", "sqpmethod")
GUESSES: tuple[str, ...] = ("lqr", "zero")
#: fatrop options of step 1b (the OCP without state bounds, whose guess is good): a smaller initial
#: barrier parameter and a faster decrease (mu <- mu^2 instead of mu^1.5) save ~1.5 of its ~7
#: iterations.  (Step 1a has no inequality, hence no barrier parameter.)
PRESOLVE_FATROP_OPTIONS: dict = {"mu_init": 1e-3, "mu_superlinear_decrease_power": 2.0}
#: fatrop options of step 2 (the full OCP): give up after 3 (not 15) consecutive iterations at
#: an "acceptable" point (KKT error <= 1e-6) that do not reach ``fatrop_tol`` -- a stall, which the
#: polish resolves.
FULL_FATROP_OPTIONS: dict = {"acceptable_iter": 3}
#: fatrop's return flag for "stopped at an acceptable point" (fatrop::IpSolverReturnFlag).
FATROP_ACCEPTABLE = 2
#: At most this many refine solves per label: after each one whose active set was wrong (a
#: coordinate assumed violated that ends inside, or one held at its bound whose multiplier exceeds
#: the OCP's penalty ``slack_linear``), those coordinates switch sides and it solves again.
REFINE_ROUNDS = 3
#: IPOPT options of the polish (step 3): start at the given primal-dual point, barely moved.
POLISH_IPOPT_OPTIONS: dict = {
    "warm_start_init_point": "yes", "mu_init": 1e-9, "warm_start_bound_push": 1e-9,
    "warm_start_bound_frac": 1e-9, "warm_start_slack_bound_push": 1e-9,
    "warm_start_slack_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-9,
}
#: The watchdog (:mod:`ampc.parallel.watchdog`) ends one label's solves, all its steps together,
#: after this many times ``MPCConfig.time_limit``: fatrop has no time option and does not look at
#: interrupts (a NaN in its first Hessian kept it in a C loop for good), so this bounds it; a label
#: has at most three IPOPT solves (polish, fallback), each bounded by ``time_limit`` itself.
LABEL_TIME_LIMIT_FACTOR = 4.0

@dataclass(frozen=True)
class MPCConfig:
    """How ampc's MPC teacher solves its OCP; every default lives here.

    What is optimised (horizon, weights, the box and its penalty) is the OCP's
    (:class:`ampc.ocp.OCP`; in a config, the ``[ocp]`` table, :class:`ampc.ocp.config.OCPConfig`).

    :param solver: ``fatrop`` (default, structure-exploiting interior point), ``ipopt``
        (the reference) or ``sqpmethod`` (SQP with the qrqp QP solver).
    :param tol: KKT tolerance of IPOPT, sqpmethod and fatrop's refine step (default 1e-10).
    :param max_iter: iteration limit of one solve (default 200).
    :param guesses: deterministic initial guesses, tried in order; lowest cost is kept.
    :param jit: compile the problem's functions to C, cached on disk (:mod:`ampc.teacher.jit`):
        ``None`` (default) when a C compiler is found, in the background (a library not in the
        cache yet compiles while the teacher labels on CasADi's virtual machine, and replaces
        it between two solves once compiled: the same labels, bit for bit), ``True`` always and
        before the first label (the build waits for the compile; a warning and no compilation if
        it fails), ``False`` never (CasADi's virtual machine, same numbers).
    :param fallback: solver that re-solves, from the same guess, a problem the main solver
        failed on (``None``: no second attempt).  The label records which solver produced it.
    :param fatrop_tol: KKT tolerance of fatrop (default 1e-9, on the scaled problem; see the
        module docstring).
    :param fatrop_max_iter: fatrop's iteration limit is ``min(max_iter, fatrop_max_iter)``
        (default 50: beyond that fatrop seldom converges and the fallback is cheaper).
    :param presolve: with fatrop, first solve the OCP without any bounds, then without the state
        bounds, and keep a solution whose constraints are inactive (step 1 of the module
        docstring; default True).
    :param polish: with fatrop, when it stalls at an acceptable point of the full OCP (or, with
        ``refine``, when the refine step fails), finish with IPOPT started from that point and its
        multipliers (step 4; default True).
    :param refine: with fatrop, stop the full OCP at ``refine_tol`` and finish with the refine step
        (step 3 of the module docstring; default True).  ``False`` is the teacher as it was before
        the refine step: the full OCP to ``fatrop_tol``, then polish or fallback (the same first
        controls to 1e-6 on 3,500 random inside and outside states; slower where fatrop stalls).
    :param refine_tol: fatrop's KKT tolerance on the full OCP before the refine step (default 1e-3:
        close enough to tell which bounds are active; 1e-4 takes about one more iteration and, as
        fewer paths get there within ``refine_max_iter``, sends more states to the fallback; 1e-2
        saves ~0.5 iterations and a few fallbacks but moved 2 of 6,200 random labels, by 5.8 and
        8.1, to other local minima).
    :param refine_max_iter: fatrop's iteration limit on the full OCP before the refine step
        (default 15; it needs ~10 on most states).  If it does not reach ``refine_tol`` by then, the
        full OCP is solved again to ``fatrop_tol`` as without refine (then polish, fallback).  A
        longer path is one where fatrop's inertia corrections or line searches departed from
        IPOPT's; the local minimum it then reaches is a different one more often (without this
        limit, the 4 of 2,700 random states whose labels differed from those without refine, by
        other local minima, had paths of 19 or more iterations), and without refine fatrop often
        stalls there and leaves the label to IPOPT.  Raising it to ``fatrop_max_iter`` (50; the
        second solve then skipped, as it would take the same path) would cut the fallbacks on
        random outside states from 56 to 19 per 1,000, but measured against 15 it moved 9 of 6,200
        random labels (0.15%; by 6e-4 to 8): states whose full OCP fatrop does not finish, so that
        the label is IPOPT's fallback, while the longer path does reach ``refine_tol`` -- near
        another local minimum.
    :param time_limit: wall-clock limit in seconds of one IPOPT solve (the reference, the polish and
        the fallback; default 60, against milliseconds for a label): no label can hang, and one past
        it is a failed label (status ``ipopt:Maximum_WallTime_Exceeded``), kept and marked.  fatrop
        is bounded by its iteration limit.
    :param sequence: also return the MPC's whole predicted control sequence ``u_0..u_{N-1}``
        (``Labels.sequence``, ``(n, N, nu)``, each control clipped to its bounds) for sequence
        prediction (:mod:`ampc.safety.sequence`); default False (labels as without it).  It enters
        the fingerprint only when True, so the fingerprints of other teachers stay as they were.
    """

    solver: str = "fatrop"
    tol: float = 1e-10
    max_iter: int = 200
    guesses: tuple[str, ...] = ("lqr",)
    jit: bool | None = None
    fallback: str | None = "ipopt"
    fatrop_tol: float = 1e-9
    fatrop_max_iter: int = 50
    presolve: bool = True
    polish: bool = True
    refine: bool = True
    refine_tol: float = 1e-3
    refine_max_iter: int = 15
    time_limit: float = 60.0
    sequence: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise AmpcError(f"unknown solver {self.solver!r}: use one of {', '.join(SOLVERS)}")
        if self.fallback is not None and self.fallback not in SOLVERS:
            raise AmpcError(f"unknown fallback solver {self.fallback!r}: use one of {', '.join(SOLVERS)}")
        bad = [g for g in self.guesses if g not in GUESSES]
        if bad or not self.guesses:
            raise AmpcError(f"unknown initial guess(es) {bad}: use some of {', '.join(GUESSES)}")
        if not (self.tol > 0 and self.fatrop_tol > 0 and self.refine_tol > 0):
            raise AmpcError("tolerances must be positive (tol, fatrop_tol, refine_tol)")
        if not self.time_limit > 0:
            raise AmpcError(f"time_limit must be positive (seconds of one IPOPT solve), got {self.time_limit}")
        if self.max_iter < 1 or self.fatrop_max_iter < 1 or self.refine_max_iter < 1:
            raise AmpcError("iteration limits must be at least 1")
        object.__setattr__(self, "guesses", tuple(self.guesses))
