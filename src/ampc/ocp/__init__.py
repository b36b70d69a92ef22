"""The optimal control problem: *what* an MPC optimises, apart from how it is solved.

An :class:`OCP` is built from a :class:`~ampc.plants.Plant` (its model and boxes) and says::

    minimise   sum_{k=0}^{N-1} l(x_k, u_k, p) + V(x_N, p)
               + soft-constraint penalties + input-rate penalty
    subject to x_0 = the measured state,  x_{k+1} = F(x_k, u_k, p)   (the plant's discrete map)
               u_low <= u_k <= u_high                                  (hard)
               the state box at k = 1..N                               (soft, hard or none)
               h_i(x_k, u_k, p) <= 0 at k = 0..N-1, and on x_N         (each hard or soft; rows on
                                                                       the state skip the measured x_0)
               x_N in a terminal set                                   (optional)
               |u_k - u_{k-1}| <= du_max                               (optional)

The default (``OCP(plant)``) is the default problem: ``l = x'Qx + u'Ru`` with the plant's
diagonal weights, ``V = x'Px`` with ``P`` from the discrete algebraic Riccati equation, the box
soft with the penalty ``slack_quadratic * s^2 + slack_linear * s``.  A teacher
(:mod:`ampc.teacher`) is built from an OCP, as acados builds a solver from an ``AcadosOcp``.

User functions (costs, constraints) are Python callables of CasADi symbols; the OCP turns each
into a :class:`casadi.Function` once, checking its shape, so that the problem can be sent to
worker processes (CasADi Functions pickle; lambdas do not) and every mistake is one line.

An input-rate term makes the previous control ``u_{-1}`` an input of the label: the OCP's
:attr:`OCP.label_plant` is the plant augmented with ``<control>_prev`` states
(:meth:`ampc.plants.Plant.with_previous_control`), whose discrete map carries ``u`` forward.
Data sets, policies and the evaluator see that plant, so ``u_prev`` is one more input column.

Parameters (:class:`Parameter`) are inputs of the label beside the state.  A parameter
named like one of the plant's ``params`` (the bicycle's ``v_r``) replaces that value in the
prediction model: ``F(x, u, p)`` is the plant's map with the CasADi symbol in its place
(:meth:`ampc.plants.Plant.discrete_expression`), so the MPC predicts with each episode's value.
A setpoint enters through ``target(p)``, the centre of the target set: the
default costs are then quadratic around it.  Every parameter must do one or the other (or enter
a user cost or constraint); one that does nothing is an error.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable, Literal, Sequence

import casadi as ca
import numpy as np
import scipy.linalg

from ampc.errors import MAX_HORIZON, AmpcError
from ampc.plants import Plant



class OCPError(AmpcError):
    """An OCP whose costs, constraints, sets or parameters do not fit its plant."""


#: ``l(x, u, p)``: a CasADi scalar of state, control and parameter symbols.
StageCost = Callable[[ca.SX, ca.SX, ca.SX], object]
#: ``V(x, p)``: a CasADi scalar.
TerminalCost = Callable[[ca.SX, ca.SX], object]
#: ``h(x, u, p)``: a CasADi column; each entry must stay ``<= 0``.
ConstraintFunction = Callable[[ca.SX, ca.SX, ca.SX], object]
#: ``r(p)``: a CasADi column of the plant's ``nx`` states, the target centre for parameters ``p``.
TargetFunction = Callable[[ca.SX], object]


@dataclass(frozen=True)
class Parameter:
    """A declared parameter ``p`` of the OCP (a setpoint, a reference, a plant constant).

    :param name: column name in data sets and the policy's input.
    :param low: lower end of its range (training and evaluation draw it uniformly in range).
    :param high: upper end.
    :param unit: unit string.
    :param nominal: the value used where none is given (default: the middle of the range).
    """

    name: str
    low: float
    high: float
    unit: str = ""
    nominal: float | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.low) and np.isfinite(self.high) and self.low <= self.high):
            raise OCPError(f"parameter {self.name!r}: range [{self.low}, {self.high}] is empty or inverted; "
                           "give low <= high, both finite")
        if self.nominal is None:
            object.__setattr__(self, "nominal", (self.low + self.high) / 2)


@dataclass(frozen=True)
class PathConstraint:
    """``h(x_k, u_k, p) <= 0`` at every stage k = 0..N-1 (and on ``x_N`` with ``terminal``).

    A row of ``h`` that does not depend on ``x`` is a constraint on the control and holds at
    every k = 0..N-1; a row on the state holds where ``stages`` says (``x_0`` is measured).

    :param h: the constraint function; its output may have several rows.
    :param name: for messages and labels.
    :param soft: penalise a violation ``s >= 0`` by ``slack_quadratic * s^2 + slack_linear * s``
        instead of forbidding it (a hard constraint can make the OCP infeasible from some states).
    :param slack_quadratic: weight of the squared violation (soft only).
    :param slack_linear: weight of the violation (an exact penalty where it exceeds the
        constraint's multiplier; soft only).
    :param stages: ``"path"`` (k = 1..N-1 for the state, 0..N-1 for the control; default, as the
        state box: ``x_0`` is measured and cannot be helped) or ``"all"`` (also k = 0).
    :param terminal: also on ``x_N``: the rows that do not depend on ``u``, as ``h(x_N, 0, p) <= 0``
        (default True; with ``stages="path"`` a state constraint then holds at k = 1..N, as the
        state box does).
    """

    h: ConstraintFunction
    name: str = "h"
    soft: bool = False
    slack_quadratic: float = 1e3
    slack_linear: float = 1e2
    stages: Literal["path", "all"] = "path"
    terminal: bool = True

    def __post_init__(self) -> None:
        if not callable(self.h):
            raise OCPError(f"constraint {self.name!r}: h must be a callable h(x, u, p), got a {type(self.h).__name__}")
        if self.stages not in ("path", "all"):
            raise OCPError(f"constraint {self.name!r}: stages must be path or all, got {self.stages!r}")
        if not (self.slack_quadratic >= 0 and self.slack_linear >= 0):
            raise OCPError(f"constraint {self.name!r}: slack weights must be non-negative")


@dataclass(frozen=True)
class TerminalSet:
    """A constraint on ``x_N``: ``x'Px <= level`` (``kind="ellipsoid"``, ``P`` the OCP's terminal
    weight unless given) or ``low <= x <= high`` (``kind="box"``)."""

    kind: Literal["ellipsoid", "box"] = "ellipsoid"
    level: float = 1.0
    matrix: np.ndarray | None = None
    low: Sequence[float] | None = None
    high: Sequence[float] | None = None


@dataclass(frozen=True)
class InputRate:
    """A term on ``du_k = u_k - u_{k-1}`` (k = 0..N-1, ``u_{-1}`` the previous control).

    :param weight: ``du' W du`` added to the stage cost (a diagonal as a sequence, or a matrix).
    :param bound: ``|du_k| <= bound`` per control, hard (``None``: unbounded).
    """

    weight: Sequence[float] | np.ndarray | None = None
    bound: Sequence[float] | None = None


def _matrix(value, n: int, what: str) -> np.ndarray:
    m = np.asarray(value, dtype=float)
    if m.ndim == 1:
        m = np.diag(m)
    if m.shape != (n, n):
        raise OCPError(f"{what} must be {n} x {n} (or {n} diagonal entries), got shape {np.shape(value)}")
    if not np.all(np.isfinite(m)):
        raise OCPError(f"{what} has non-finite entries")
    return m


def _symbolic(fn: Callable, args: list[ca.SX], rows: int | None, what: str) -> ca.SX:
    """``fn(*args)`` as a CasADi column, with a one-line error for anything else."""
    try:
        out = fn(*args)
    except Exception as exc:
        # CasADi's messages span lines (the call site, then the reason): keep the reason
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise OCPError(f"{what} raised {type(exc).__name__}: {lines[-1] if lines else ''}; write it with CasADi "
                       f"operations on its symbolic arguments (x has {args[0].numel()} entries, u "
                       f"{args[1].numel() if len(args) > 2 else 0}, p {args[-1].numel()})") from None
    try:
        out = ca.vertcat(*ca.vertsplit(ca.SX(out) if not isinstance(out, (ca.SX, ca.MX)) else out))
    except Exception:
        raise OCPError(f"{what} returned a {type(out).__name__}, not a CasADi expression") from None
    if isinstance(out, ca.MX):
        raise OCPError(f"{what} returned an MX expression; write it with the SX symbols it is given")
    if out.size2() != 1 or (rows is not None and out.size1() != rows):
        raise OCPError(f"{what} must return {'a scalar' if rows == 1 else 'a column'}, got shape {out.shape}")
    return out


def check_scalars(horizon: int, state_bounds: str, slack_quadratic: float, slack_linear: float) -> None:
    """Raise :class:`OCPError` unless the OCP's scalar settings are valid (also checked by
    :class:`ampc.ocp.config.OCPConfig`, before any plant is built)."""
    if int(horizon) != horizon or horizon < 1:
        raise OCPError(f"horizon must be a whole number >= 1, got {horizon}")
    if horizon > MAX_HORIZON:
        raise OCPError(f"horizon = {horizon} is more than the maximum {MAX_HORIZON} (the NLP, its build and "
                       "every solve grow with it); choose a shorter horizon")
    if state_bounds not in ("soft", "hard", "none"):
        raise OCPError(f"state_bounds must be soft, hard or none, got {state_bounds!r}")
    if not (slack_quadratic >= 0 and slack_linear >= 0):
        raise OCPError("slack weights must be non-negative")


@dataclass(frozen=True)
class OCP:
    """The optimal control problem of an MPC on ``plant`` (see the module docstring).

    :param plant: the prediction model and its boxes.
    :param horizon: N, control intervals.
    :param Q: state weight of the default stage cost: ``nx`` diagonal entries or a full matrix
        (default: the plant's ``cost_q``, else identity).
    :param R: control weight of the default stage cost (default: the plant's ``cost_r``).
    :param P: terminal weight (default: the DARE solution of the linearisation at the origin
        with ``Q``, ``R``; also the ellipsoidal terminal set's matrix).
    :param stage_cost: ``l(x, u, p)`` replacing ``x'Qx + u'Ru``.
    :param terminal_cost: ``V(x, p)`` replacing ``x'Px``.
    :param state_bounds: the plant's box on ``x_1..x_N``: ``"soft"``,
        ``"hard"`` or ``"none"``.
    :param slack_quadratic: weight of the squared box violation (soft box).
    :param slack_linear: weight of the box violation (soft box).
    :param constraints: extra path constraints, each hard or soft.
    :param terminal_set: a constraint on ``x_N`` (hard).
    :param input_rate: a penalty or bound on ``u_k - u_{k-1}`` (makes ``u_{-1}`` an input).
    :param parameters: declared parameters ``p``, inputs of the costs and constraints; one
        named like a key of the plant's ``params`` is that plant parameter in the prediction model.
    :param target: ``r(p)``, the centre of the target set for parameters ``p`` (a setpoint; a
        CasADi column of the plant's states).  With it the default costs are
        ``(x - r)'Q(x - r) + u'Ru`` and ``(x - r)'P(x - r)``.  ``None`` (default): the plant's
        ``target_centre`` (else the origin), the costs around the origin as before.
    """

    plant: Plant
    horizon: int = 20
    Q: Sequence[float] | np.ndarray | None = None
    R: Sequence[float] | np.ndarray | None = None
    P: np.ndarray | None = None
    stage_cost: StageCost | None = None
    terminal_cost: TerminalCost | None = None
    state_bounds: Literal["soft", "hard", "none"] = "soft"
    slack_quadratic: float = 1e3
    slack_linear: float = 1e2
    constraints: tuple[PathConstraint, ...] = ()
    terminal_set: TerminalSet | None = None
    input_rate: InputRate | None = None
    parameters: tuple[Parameter, ...] = ()
    target: TargetFunction | None = None
    #: CasADi Functions compiled from the callables (built in ``__post_init__``; picklable).
    functions: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        plant = self.plant
        if not isinstance(plant, Plant):
            raise OCPError(f"an OCP needs an ampc.plants.Plant, got a {type(plant).__name__}")
        nx, nu = plant.nx, plant.nu
        check_scalars(self.horizon, self.state_bounds, self.slack_quadratic, self.slack_linear)
        object.__setattr__(self, "constraints", tuple(self.constraints))
        object.__setattr__(self, "parameters", tuple(self.parameters))
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise OCPError(f"parameter names repeat: {names}")
        for p in self.parameters:
            if not isinstance(p, Parameter):
                raise OCPError(f"parameters must be ampc.ocp.Parameter objects, got a {type(p).__name__}")
        clash = sorted(set(names) & set((*self.label_plant.state_names, *plant.control_names)))
        if clash:
            raise OCPError(f"parameter(s) {clash} are named like states or controls of plant {plant.name!r}; "
                           "rename them (they become columns beside the states)")
        if self.target is not None and not callable(self.target):
            raise OCPError(f"target must be a callable r(p) of the parameters, got a {type(self.target).__name__}")
        q = self.Q if self.Q is not None else (plant.cost_q or (1.0,) * nx)
        r = self.R if self.R is not None else (plant.cost_r or (1.0,) * nu)
        object.__setattr__(self, "Q", _matrix(q, nx, "Q"))
        object.__setattr__(self, "R", _matrix(r, nu, "R"))
        if self.P is not None:
            object.__setattr__(self, "P", _matrix(self.P, nx, "P"))
        else:
            self._check_equilibrium()
            object.__setattr__(self, "P", self._dare()[1])
        for c in self.constraints:
            if not isinstance(c, PathConstraint):
                raise OCPError(f"constraints must be PathConstraint objects, got a {type(c).__name__}")
        self._build_functions()

    # ------------------------------------------------------------------ sizes
    @property
    def nx(self) -> int:
        return self.plant.nx

    @property
    def nu(self) -> int:
        return self.plant.nu

    @property
    def n_params(self) -> int:
        """Number of declared parameters."""
        return len(self.parameters)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def plant_parameter_names(self) -> tuple[str, ...]:
        """The declared parameters that are plant parameters (keys of the plant's ``params``)."""
        return tuple(n for n in self.parameter_names if n in self.plant.params)

    def target_centre(self, params: np.ndarray | None = None) -> np.ndarray:
        """The target centre (the plant's ``nx`` states) per row of ``params`` ``(n, np)``
        (``None``: one row, the nominal values): ``target(p)``, else the plant's ``target_centre``
        (else the origin) for every row."""
        p = np.atleast_2d(self.nominal_parameters if params is None else np.asarray(params, dtype=float))
        p = p.reshape(len(p), self.n_params)
        if "target" not in self.functions:
            centre = np.zeros(self.nx) if self.plant.target_centre is None else np.asarray(self.plant.target_centre)
            return np.tile(np.asarray(centre, dtype=float), (len(p), 1))
        return np.asarray(self.functions["target"](p.T), dtype=float).T.reshape(len(p), self.nx)

    def step(self, states: np.ndarray, controls: np.ndarray, params: np.ndarray | None = None,
             *, simulator: Plant | None = None) -> np.ndarray:
        """One step of the label plant (or ``simulator``, a plant with the same states) per row,
        with the plant parameters among ``params`` ``(n, np)`` (the OCP's parameters per row)."""
        sim = simulator or self.label_plant
        names = [n for n in self.parameter_names if n in sim.params]
        if params is None or not names:
            return sim.step(states, controls)
        idx = [self.parameter_names.index(n) for n in names]
        p = np.asarray(params, dtype=float).reshape(-1, self.n_params)[:, idx]
        return sim.parametric_step(states, controls, p, names)

    @property
    def nominal_parameters(self) -> np.ndarray:
        return np.array([p.nominal for p in self.parameters], dtype=float)

    @cached_property
    def label_plant(self) -> Plant:
        """The plant whose states are the label's inputs: the plant itself, or with an input-rate
        term the plant augmented with its previous control (``<control>_prev`` states)."""
        return self.plant.with_previous_control() if self.input_rate is not None else self.plant

    # ------------------------------------------------------------------ the standard form
    @property
    def is_standard(self) -> bool:
        """Whether the problem is the default OCP's form: any costs, the soft state box and the
        control bounds as the only inequalities, no rate term (the fast teacher's presolve and
        refine steps assume this).  Parameters (a setpoint, a plant parameter in the prediction
        model) keep the form: they enter the costs and the model, not the inequalities."""
        return (not self.constraints and self.terminal_set is None and self.input_rate is None
                and self.state_bounds == "soft")

    def _check_equilibrium(self) -> None:
        """Refuse (one line, when the OCP is built, never after training) a plant whose origin with
        zero control is no equilibrium: the default terminal weight and the LQR guess linearise
        there, and a policy would be taught to hold a state the plant cannot hold."""
        plant = self.plant
        x0, u0 = np.zeros((1, plant.nx)), np.zeros((1, plant.nu))
        with np.errstate(all="ignore"):
            moved = np.asarray(plant.step(x0, u0), dtype=float).ravel()
        half = np.maximum((plant.state_box[:, 1] - plant.state_box[:, 0]) / 2, 1e-12)
        drift = np.where(np.isfinite(moved), np.abs(moved) / half, np.inf)
        if np.all(drift <= EQUILIBRIUM_TOLERANCE):
            return
        i = int(np.argmax(drift))
        raise OCPError(f"plant {plant.name!r}: the origin with zero control is no equilibrium (state "
                       f"{plant.state_names[i]!r} moves to {moved[i]:.4g} in one step), but the default OCP "
                       "linearises there; write the plant in deviations from an equilibrium (x - x_eq, u - u_eq), "
                       "or give the OCP an explicit P (and a target= setpoint that is an equilibrium)")

    def _dare(self) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.plant.linearise()
        try:
            p = scipy.linalg.solve_discrete_are(a, b, self.Q, self.R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise OCPError(f"no terminal weight P: the Riccati equation of plant {self.plant.name!r} at the "
                           f"origin has no stabilising solution ({exc}); give P explicitly") from None
        k = np.linalg.solve(self.R + b.T @ p @ b, b.T @ p @ a)
        return k, p

    @cached_property
    def lqr_gain(self) -> np.ndarray:
        """``K`` of the LQR law ``u = -K x`` of the linearisation at the origin with ``Q``, ``R``."""
        a, b = self.plant.linearise()
        return np.linalg.solve(self.R + b.T @ self.P @ b, b.T @ self.P @ a)

    # ------------------------------------------------------------------ functions
    def _build_functions(self) -> None:
        nx, nu, npar = self.nx, self.nu, self.n_params
        x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
        f = self.functions
        e = x  # the state's deviation from the target centre in the default costs
        if self.target is not None:
            r = _symbolic(self.target, [p], nx, "target(p)")
            f["target"] = ca.Function("r", [p], [r], ["p"], ["r"])
            e = x - r
        if self.stage_cost is None:
            stage = ca.bilin(ca.DM(self.Q), e) + ca.bilin(ca.DM(self.R), u)
        else:
            stage = _symbolic(self.stage_cost, [x, u, p], 1, "stage_cost(x, u, p)")
        if self.terminal_cost is None:
            terminal = ca.bilin(ca.DM(self.P), e)
        else:
            terminal = _symbolic(self.terminal_cost, [x, p], 1, "terminal_cost(x, p)")
        f["stage_cost"] = ca.Function("l", [x, u, p], [stage], ["x", "u", "p"], ["l"])
        f["terminal_cost"] = ca.Function("V", [x, p], [terminal], ["x", "p"], ["V"])
        cons = []
        for i, c in enumerate(self.constraints):
            h = _symbolic(c.h, [x, u, p], None, f"constraint {c.name!r} h(x, u, p)")
            cons.append(ca.Function(f"h{i}", [x, u, p], [h], ["x", "u", "p"], ["h"]))
        f["constraints"] = tuple(cons)
        in_model = self.plant_parameter_names
        if in_model:  # F(x, u, p): the label plant's map with the plant parameters from p
            lp = self.label_plant
            xl, ul = ca.SX.sym("x", lp.nx), ca.SX.sym("u", nu)
            values = {n: p[self.parameter_names.index(n)] for n in in_model}
            f["dynamics"] = ca.Function("F", [xl, ul, p], [lp.discrete_expression(xl, ul, values)],
                                        ["x", "u", "p"], ["x_next"])
        used = ca.vertcat(stage, terminal, *[c(x, u, p) for c in cons], *([f["target"](p)] if "target" in f else []))
        idle = [q.name for i, q in enumerate(self.parameters)
                if q.name not in in_model and not ca.depends_on(used, p[i])]
        if idle:
            raise OCPError(f"parameter(s) {idle} are neither parameters of plant {self.plant.name!r} (known: "
                           f"{', '.join(sorted(self.plant.params)) or 'none'}) nor used by a cost, constraint or "
                           "the target; rename or remove them")
        if self.input_rate is not None:
            rate = self.input_rate
            w = None if rate.weight is None else _matrix(rate.weight, nu, "input_rate.weight")
            bound = None if rate.bound is None else np.asarray(rate.bound, dtype=float).reshape(-1)
            if bound is not None and (bound.shape != (nu,) or not np.all(bound > 0)):
                raise OCPError(f"input_rate.bound needs {nu} positive entries, got {rate.bound}")
            if w is None and bound is None:
                raise OCPError("input_rate needs a weight, a bound or both")
            f["rate_weight"], f["rate_bound"] = w, bound
        if self.terminal_set is not None:
            ts = self.terminal_set
            if ts.kind == "ellipsoid":
                m = self.P if ts.matrix is None else _matrix(ts.matrix, nx, "terminal_set.matrix")
                if not ts.level > 0:
                    raise OCPError(f"terminal_set.level must be positive, got {ts.level}")
                f["terminal_set"] = ca.Function("terminal_set", [x], [ca.bilin(ca.DM(m), x) - ts.level])
            elif ts.kind == "box":
                lo, hi = (np.asarray(v, dtype=float).reshape(-1) for v in (ts.low, ts.high))
                if lo.shape != (nx,) or hi.shape != (nx,) or not np.all(lo < hi):
                    raise OCPError(f"terminal_set box needs low < high with {nx} entries each")
                f["terminal_set"] = ca.Function("terminal_set", [x], [ca.vertcat(x - hi, lo - x)])
            else:
                raise OCPError(f"terminal_set.kind must be ellipsoid or box, got {ts.kind!r}")

    def stage_cost_function(self) -> ca.Function:
        """``l(x, u, p)`` as a CasADi Function."""
        return self.functions["stage_cost"]

    def terminal_cost_function(self) -> ca.Function:
        """``V(x, p)`` as a CasADi Function."""
        return self.functions["terminal_cost"]

    def closed_loop_cost(self, states: np.ndarray, controls: np.ndarray, params: np.ndarray | None = None) -> np.ndarray:
        """Sum over the steps of ``l(x_t, u_t, p)`` per episode: ``states`` (n, T+1, nx) of the
        label plant (its first ``nx`` columns are the plant's), ``controls`` (n, T, nu), ``params``
        (n, np) one row per episode (default: the nominal values)."""
        states, controls = np.asarray(states, dtype=float), np.asarray(controls, dtype=float)
        n, t = controls.shape[:2]
        x = states[:, :t, : self.nx].reshape(-1, self.nx)
        u = controls.reshape(-1, self.nu)
        if params is None:  # the nominal values
            p = np.tile(self.nominal_parameters, (len(x), 1))
        else:  # one row per episode
            p = np.repeat(np.asarray(params, dtype=float).reshape(n, self.n_params), t, axis=0)
        with np.errstate(all="ignore"):
            values = np.asarray(self.functions["stage_cost"](x.T, u.T, p.T)).reshape(-1)
        return values.reshape(n, t).sum(axis=1)

    # ------------------------------------------------------------------ identity
    def describe(self) -> dict:
        """A JSON-ready description (for manifests and run records)."""
        return {
            "plant": self.plant.name, "horizon": int(self.horizon), "Q": self.Q.tolist(), "R": self.R.tolist(),
            "P": self.P.tolist(), "state_bounds": self.state_bounds, "slack_quadratic": self.slack_quadratic,
            "slack_linear": self.slack_linear, "stage_cost": "quadratic" if self.stage_cost is None else "custom",
            "terminal_cost": "quadratic" if self.terminal_cost is None else "custom",
            "constraints": [{"name": c.name, "soft": c.soft, "slack_quadratic": c.slack_quadratic,
                             "slack_linear": c.slack_linear, "stages": c.stages, "terminal": c.terminal}
                            for c in self.constraints],
            "terminal_set": None if self.terminal_set is None else {
                "kind": self.terminal_set.kind, "level": self.terminal_set.level},
            "input_rate": None if self.input_rate is None else {
                "weight": None if self.functions["rate_weight"] is None else self.functions["rate_weight"].tolist(),
                "bound": None if self.functions["rate_bound"] is None else self.functions["rate_bound"].tolist()},
            "parameters": [dataclasses.asdict(p) for p in self.parameters],
            **({"target": "custom"} if self.target is not None else {}),
        }

    @cached_property
    def fingerprint(self) -> str:
        """SHA-256 over the description (the plant's too) and what the cost, constraint and dynamics
        functions compute.

        Each function is fingerprinted by its sizes and its values at 16 seeded points (rounded to
        12 significant digits), not by its serialised text: the same problem gives the same
        fingerprint in every process (a serialised expression graph need not be byte-identical).
        """
        # the plant's whole description: its boxes and control bounds are constraints of the OCP
        h = hashlib.sha256(repr((self.describe(), self.plant.describe())).encode())
        functions = [self.functions[k] for k in ("stage_cost", "terminal_cost", "terminal_set", "target", "dynamics")
                     if k in self.functions]
        for fn in [*functions, *self.functions["constraints"], self.plant.discrete]:
            h.update(function_digest(fn).encode())
        return h.hexdigest()

    def __getstate__(self) -> dict:
        # The user's callables may be lambdas: send the CasADi Functions made from them instead.
        state = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        state["stage_cost"] = None if self.stage_cost is None else _FromFunction(self.functions["stage_cost"])
        state["terminal_cost"] = None if self.terminal_cost is None else _FromFunction(self.functions["terminal_cost"])
        state["constraints"] = tuple(dataclasses.replace(c, h=_FromFunction(fn))
                                     for c, fn in zip(self.constraints, self.functions["constraints"]))
        state["target"] = None if self.target is None else _FromFunction(self.functions["target"])
        return state

    def __setstate__(self, state: dict) -> None:
        for key, value in state.items():
            object.__setattr__(self, key, value)


def function_digest(fn: ca.Function, points: int = 16) -> str:
    """A digest of what ``fn`` computes: its input and output sizes and its outputs, rounded to 12
    significant digits, at ``points`` seeded random inputs (standard normal, seed 0)."""
    rng = np.random.default_rng(0)
    h = hashlib.sha256(repr([(fn.size_in(i), fn.size_out(j)) for i in range(fn.n_in())
                             for j in range(fn.n_out())]).encode())
    for _ in range(points):
        args = [rng.standard_normal(fn.size_in(i)) for i in range(fn.n_in())]
        with np.errstate(all="ignore"):
            outs = fn.call([ca.DM(a) for a in args])
        for out in outs:
            value = np.asarray(out.full(), dtype=float).ravel()
            h.update(np.char.mod("%.12g", value).tobytes() if value.size else b"")
    return h.hexdigest()


class _FromFunction:
    """A CasADi Function called like the user's callable it was made from (picklable)."""

    def __init__(self, function: ca.Function) -> None:
        self.function = function

    def __call__(self, *args):
        return self.function(*args)


def default_ocp(plant: Plant, **overrides) -> OCP:
    """the default OCP for ``plant`` (with any field replaced by ``overrides``)."""
    return OCP(plant, **overrides)


#: The largest one-step drift of the origin under zero control, as a share of each state's box
#: half-width, that still counts as an equilibrium (rounding of the RK4 map).
EQUILIBRIUM_TOLERANCE = 1e-9


__all__ = ["OCP", "OCPError", "InputRate", "Parameter", "PathConstraint", "TerminalSet", "check_scalars", "default_ocp", "function_digest"]
