"""The sensitivity computation of ``ampc.teacher.sensitivity`` before it was made fast: the
reference that ``tests/teacher/test_sensitivity_fast.py`` and ``benchmarks/sensitivity.py``
compare the fast one with (the same numbers, the same degenerate flags)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sparse
import scipy.sparse.linalg  # noqa: F401  (sparse.linalg.splu)

from ampc.teacher.problem import NLP
from ampc.teacher.sensitivity import Sensitivity, SensitivityConfig


class ReferenceSensitivity:
    """``ampc.teacher.sensitivity.KKTSensitivity`` as it was before it was made fast (commit
    9ce1bed), unchanged but for names: the full KKT system with the active bounds as identity
    rows, assembled by ``scipy.sparse`` and factorised by SuperLU, on CasADi's virtual machine.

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
