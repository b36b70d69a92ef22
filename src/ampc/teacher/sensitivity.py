"""Sensitivities of the MPC's first control: ``du0*/dx0`` and ``du0*/dp`` at a solution.

The implicit function theorem on the KKT system of the full NLP (:mod:`ampc.teacher.problem`)
at the solution's active set.  The computation needs only the solution's trajectory, never the
solver's multipliers, so it is the same for every path of the teacher (fatrop's presolve and
refine steps, fatrop on the full OCP, IPOPT's polish and fallback, IPOPT or sqpmethod as the main
solver)::

    w    the full NLP's point (the trajectory, slacks at their optimal values)
    A    the active rows of c(w) = (g(w), w) within ``active_tol`` of a bound (equalities always)
    lam  least-squares multipliers of grad f + J_A' lam = 0 (checked: the residual within
         ``stationarity_tol``, each active inequality's multiplier of the right sign and larger
         than ``multiplier_tol``: strict complementarity)
    [H  J_A'] [dw/dp  ]     [H_wp ]
    [J_A  0 ] [dlam/dp] = - [J_Ap ]     H the Lagrangian's Hessian, p = (x0, OCP parameters)

``du0/dp`` are the rows of the first control in ``dw/dp``.  A row whose active set is degenerate
(an active inequality with a zero multiplier, an inactive one nearly at its bound, a multiplier
of the wrong sign, linearly dependent
active constraints, a singular KKT matrix, or a point that is not a KKT point within the
tolerances) is flagged and gets ``nan``: there the label map has a kink and no derivative.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sparse

from ampc.teacher.problem import NLP


@dataclass(frozen=True)
class SensitivityConfig:
    """Tolerances of the active-set sensitivity (every default lives here).

    :param active_tol: a row within ``active_tol * max(1, |bound|)`` of a bound is active (the
        solvers relax bounds by 1e-8 and converge to ~1e-9).
    :param near_tol: a row nearer than ``near_tol * max(1, |bound|)`` to a bound but not active is
        degenerate: an interior-point solver converges to such a point, with a gap and a
        multiplier both small, only near a degenerate active set (both the gap and the
        multiplier zero), where the label map has a kink.
    :param multiplier_tol: an active inequality whose multiplier is below
        ``multiplier_tol * max(1, max |multiplier|)`` (or of the wrong sign) is degenerate.
    :param stationarity_tol: largest ``|grad f + J_A' lam|`` relative to ``max(1, |grad f|)`` for
        the point to count as a KKT point of the active set.
    """

    active_tol: float = 1e-6
    near_tol: float = 1e-4
    multiplier_tol: float = 1e-6
    stationarity_tol: float = 1e-5


@dataclass(frozen=True)
class Sensitivity:
    """The sensitivity of one solution.

    :ivar jacobian_state: ``(nu, nx)`` ``du0*/dx0`` (``nan`` where degenerate).
    :ivar jacobian_param: ``(nu, np)`` ``du0*/dp`` (``nan`` where degenerate).
    :ivar degenerate: whether the active set is degenerate (then no derivative is given).
    :ivar reason: why it is degenerate (``""`` otherwise).
    :ivar active_set: the active rows of ``(g(w), w)`` (a row ``i`` at its lower bound as
        ``-1 - i``, at its upper bound or an equality as ``i``).
    """

    jacobian_state: np.ndarray
    jacobian_param: np.ndarray
    degenerate: bool
    reason: str = ""
    active_set: tuple[int, ...] = ()


class KKTSensitivity:
    """The sensitivity of the first control of ``nlp`` (the teacher's full NLP).

    :param nlp: the NLP; its parameter vector is ``(x0, p, sigma)``.
    :param nx: size of ``x0``.
    :param n_params: size of ``p``.
    :param u_index: positions of the first control in the decision vector.
    :param config: tolerances.
    """

    def __init__(self, nlp: NLP, nx: int, n_params: int, u_index: np.ndarray,
                 config: SensitivityConfig | None = None) -> None:
        self.config = config or SensitivityConfig()
        self.nx, self.n_params, self.u_index = nx, n_params, np.asarray(u_index)
        w, p, f, g = nlp.nlp["x"], nlp.nlp["p"], nlp.nlp["f"], nlp.nlp["g"]
        lam = ca.SX.sym("lam_g", g.numel())
        q = p[: nx + n_params]  # the differentiated parameters (not sigma)
        grad_l = ca.gradient(f + ca.dot(lam, g), w)
        self._first = ca.Function("sens_first", [w, p], [g, ca.jacobian(g, w), ca.gradient(f, w), ca.jacobian(g, q)])
        self._second = ca.Function("sens_second", [w, p, lam], [ca.jacobian(grad_l, w), ca.jacobian(grad_l, q)])
        lower = np.concatenate([nlp.lbg.full().ravel(), nlp.lbx.full().ravel()])
        upper = np.concatenate([nlp.ubg.full().ravel(), nlp.ubx.full().ravel()])
        self.lower, self.upper = lower, upper
        self.equality = np.isfinite(lower) & (lower == upper)
        self.ng, self.nw = g.numel(), w.numel()

    def __call__(self, w: np.ndarray, x0: np.ndarray, params: np.ndarray) -> Sensitivity:
        """The sensitivity at the point ``w`` of the NLP with ``x0`` and ``params``."""
        cfg, nu, nq = self.config, len(self.u_index), self.nx + self.n_params
        nan = Sensitivity(np.full((nu, self.nx), np.nan), np.full((nu, self.n_params), np.nan), True)
        p = np.concatenate([x0, params, [1.0]])
        g, jg, grad_f, jgp = self._first(w, p)
        c = np.concatenate([g.full().ravel(), w])
        grad_f = grad_f.full().ravel()
        jc = sparse.vstack([_csc(jg), sparse.identity(self.nw, format="csc")], format="csr")
        jcp = sparse.vstack([_csc(jgp), sparse.csc_matrix((self.nw, nq))], format="csr")
        with np.errstate(invalid="ignore"):
            at_low = c - self.lower <= cfg.active_tol * np.maximum(1, np.abs(self.lower))
            at_high = self.upper - c <= cfg.active_tol * np.maximum(1, np.abs(self.upper))
        at_low &= np.isfinite(self.lower)
        at_high &= np.isfinite(self.upper)
        with np.errstate(invalid="ignore"):
            near = (((c - self.lower <= cfg.near_tol * np.maximum(1, np.abs(self.lower))) & ~at_low
                     & np.isfinite(self.lower))
                    | ((self.upper - c <= cfg.near_tol * np.maximum(1, np.abs(self.upper))) & ~at_high
                       & np.isfinite(self.upper)))
        rows = np.flatnonzero(self.equality | at_low | at_high)
        m = len(rows)
        active = tuple(int(i) if not at_low[i] or self.equality[i] else -1 - int(i) for i in rows)
        nan = Sensitivity(nan.jacobian_state, nan.jacobian_param, True, active_set=active)
        if near[~self.equality].any():
            return _with(nan, f"{int(near[~self.equality].sum())} constraints near their bounds, not active")
        if m > self.nw:
            return _with(nan, "more active constraints than variables")
        ja = jc[rows].tocsc()
        # least-squares multipliers of J_A' lam = -grad f by the augmented system [I J_A'; J_A 0]
        # (singular exactly where the active gradients are dependent: LICQ fails)
        zero = sparse.csc_matrix((m, m))
        try:
            aug = sparse.linalg.splu(sparse.bmat([[sparse.identity(self.nw), ja.T], [ja, zero]], format="csc"))
            lam = aug.solve(np.concatenate([-grad_f, np.zeros(m)]))[self.nw:]
        except RuntimeError:
            return _with(nan, "linearly dependent active constraints")
        residual = np.abs(grad_f + ja.T @ lam).max()
        if not np.isfinite(residual) or residual > cfg.stationarity_tol * max(1.0, np.abs(grad_f).max()):
            return _with(nan, f"not a KKT point of its active set (residual {residual:.2g})")
        # signs: L = f + lam' c; an upper bound's multiplier >= 0, a lower bound's <= 0
        ineq = ~self.equality[rows]
        signed = np.where(at_high[rows], lam, -lam)
        floor = cfg.multiplier_tol * max(1.0, np.abs(lam).max() if m else 1.0)
        weak = ineq & (signed <= floor)
        if weak.any():
            return _with(nan, f"{int(weak.sum())} active inequalities with a zero or wrong-signed multiplier")
        lam_g = np.zeros(self.ng)
        in_g = rows < self.ng
        lam_g[rows[in_g]] = lam[in_g]
        h, hp = self._second(w, p, lam_g)
        kkt = sparse.bmat([[_csc(h), ja.T], [ja, zero]], format="csc")
        rhs = -np.vstack([_csc(hp).toarray(), jcp[rows].toarray()])
        try:
            sol = sparse.linalg.splu(kkt).solve(rhs)
        except RuntimeError:
            return _with(nan, "singular KKT matrix")
        if not np.all(np.isfinite(sol)) or np.abs(kkt @ sol - rhs).max() > cfg.stationarity_tol * max(1.0, np.abs(rhs).max()):
            return _with(nan, "singular KKT matrix")
        du = sol[self.u_index]
        return Sensitivity(du[:, : self.nx], du[:, self.nx:], False, active_set=active)


def _csc(m: ca.DM) -> sparse.csc_matrix:
    """A CasADi sparse matrix as a SciPy one."""
    sp = m.sparsity()
    indptr, indices = sp.colind(), sp.row()
    return sparse.csc_matrix((np.array(m.nonzeros()), indices, indptr), shape=(m.size1(), m.size2()))


def _with(s: Sensitivity, reason: str) -> Sensitivity:
    return Sensitivity(s.jacobian_state, s.jacobian_param, True, reason, s.active_set)
