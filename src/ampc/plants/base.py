"""The plant type: data plus one symbolic dynamics function.

A :class:`Plant` holds the names, units, training box, control bounds and sampling time of a
system, and its continuous dynamics ``f(x, u)`` written once with CasADi symbolics.  Everything
else is derived from that one function:

* :meth:`Plant.discrete` -- the discrete map ``F(x, u)``: zero-order hold on ``u`` and classic RK4
  with ``substeps`` steps per control interval;
* :meth:`Plant.step` -- a vectorised NumPy step for a batch of states (the same CasADi map,
  evaluated column-wise in C);
* :meth:`Plant.parametric_step` -- the same with some plant parameters given per row
  (:meth:`Plant.parametric_discrete`: ``F(x, u, p)``, the MPC's model when an OCP declares them);
* :meth:`Plant.linearise` -- the Jacobians ``A = dF/dx`` and ``B = dF/du`` at a point.

A model mismatch between simulator and teacher is a second plant made by
:meth:`Plant.with_mismatch` (finer sub-steps, other parameter values).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

#: ``dynamics(x, u, params) -> xdot`` with ``x``, ``u`` CasADi column vectors (SX or MX) and
#: ``params`` a mapping of parameter name to value.  Must return something ``ca.vertcat`` accepts.
Dynamics = Callable[[ca.SX, ca.SX, Mapping[str, float]], object]


def rk4(f: Callable[[object, object], object], x: object, u: object, h: float, substeps: int) -> object:
    """Classic fourth-order Runge-Kutta over ``substeps`` steps of ``h / substeps`` (ZOH on u)."""
    dt = h / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + dt / 2 * k1, u)
        k3 = f(x + dt / 2 * k2, u)
        k4 = f(x + dt * k3, u)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@dataclass(frozen=True)
class Plant:
    """A controlled system: x' = f(x, u), sampled every ``dt`` seconds.

    :param name: short identifier, used on the command line and in files.
    :param state_names: one name per state (column names in data sets).
    :param state_units: one unit string per state.
    :param control_names: one name per control (column names in data sets).
    :param control_units: one unit string per control.
    :param state_box: ``(nx, 2)`` lower and upper corners of the training box B.
    :param control_bounds: ``(nu, 2)`` hard lower and upper control bounds.
    :param dt: control interval in seconds.
    :param dynamics: continuous dynamics ``f(x, u, params)`` in CasADi symbolics.
    :param params: physical parameters passed to ``dynamics`` (e.g. wheelbase).
    :param substeps: RK4 steps per control interval.
    :param cost_q: default diagonal of the MPC state weight Q.
    :param cost_r: default diagonal of the MPC control weight R.
    :param target_set: per-state half-widths of the target set around ``target_centre`` that an
        episode must end in to succeed; ``None``: 5% of the box half-width.
    :param description: one line shown by ``ampc plants``.
    :param target_centre: the centre of the target set (default: the origin).
    :param discrete_dynamics: ``F(x, u, params) -> x_next`` in CasADi symbolics, when the plant
        is given in discrete time; it replaces the RK4 map of ``dynamics`` (which then serves
        only :meth:`xdot`).  A plant augmented with its previous control
        (:meth:`with_previous_control`) is one.
    """

    name: str
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    control_names: tuple[str, ...]
    control_units: tuple[str, ...]
    state_box: np.ndarray
    control_bounds: np.ndarray
    dt: float
    dynamics: Dynamics
    params: Mapping[str, float] = field(default_factory=dict)
    substeps: int = 1
    cost_q: tuple[float, ...] | None = None
    cost_r: tuple[float, ...] | None = None
    target_set: tuple[float, ...] | None = None
    description: str = ""
    discrete_dynamics: Callable[[ca.SX, ca.SX, Mapping[str, float]], object] | None = None
    target_centre: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        box = np.asarray(self.state_box, dtype=float)
        ubox = np.asarray(self.control_bounds, dtype=float)
        object.__setattr__(self, "state_box", box)
        object.__setattr__(self, "control_bounds", ubox)
        object.__setattr__(self, "params", dict(self.params))
        nx, nu = len(self.state_names), len(self.control_names)
        problems = []
        if box.shape != (nx, 2):
            problems.append(f"state_box must have shape ({nx}, 2), got {box.shape}")
        elif not np.all(box[:, 0] < box[:, 1]):
            problems.append("state_box lower corners must be below upper corners")
        if ubox.shape != (nu, 2):
            problems.append(f"control_bounds must have shape ({nu}, 2), got {ubox.shape}")
        elif not np.all(ubox[:, 0] < ubox[:, 1]):
            problems.append("control_bounds lower bounds must be below upper bounds")
        if len(self.state_units) != nx or len(self.control_units) != nu:
            problems.append("one unit per state and per control is required")
        if not (self.dt > 0):
            problems.append("dt must be positive")
        if self.substeps < 1:
            problems.append("substeps must be at least 1")
        if self.target_set is None:
            half = (box[:, 1] - box[:, 0]) / 2 if box.shape == (nx, 2) else np.ones(nx)
            object.__setattr__(self, "target_set", tuple(float(h) * 0.05 for h in half))
        for label, w, n in (("cost_q", self.cost_q, nx), ("cost_r", self.cost_r, nu), ("target_set", self.target_set, nx),
                            ("target_centre", self.target_centre, nx)):
            if w is not None and len(w) != n:
                problems.append(f"{label} must have {n} entries")
        if problems:
            from ampc.errors import PlantError

            raise PlantError(f"plant {self.name!r}: " + "; ".join(problems))

    # ------------------------------------------------------------------ sizes and boxes
    nx = property(lambda self: len(self.state_names), doc="Number of states.")
    nu = property(lambda self: len(self.control_names), doc="Number of controls.")
    state_low = property(lambda self: self.state_box[:, 0], doc="Lower corner of the training box B.")
    state_high = property(lambda self: self.state_box[:, 1], doc="Upper corner of the training box B.")
    u_low = property(lambda self: self.control_bounds[:, 0], doc="Lower control bounds.")
    u_high = property(lambda self: self.control_bounds[:, 1], doc="Upper control bounds.")

    def in_box(self, states: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Boolean mask: which rows of ``states`` lie in ``scale`` x the training box."""
        centre = self.state_box.mean(axis=1)
        half = (self.state_box[:, 1] - self.state_box[:, 0]) / 2 * scale
        return np.all(np.abs(np.asarray(states) - centre) <= half, axis=-1)

    # ------------------------------------------------------------------ derived functions
    def xdot(self, x: object, u: object) -> object:
        """Continuous dynamics evaluated symbolically (CasADi SX or MX)."""
        return ca.vertcat(*ca.vertsplit(ca.vertcat(self.dynamics(x, u, self.params))))

    @cached_property
    def continuous(self) -> ca.Function:
        """``f(x, u) -> xdot`` as a CasADi Function."""
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        return ca.Function("f", [x, u], [self.xdot(x, u)], ["x", "u"], ["xdot"])

    @cached_property
    def discrete(self) -> ca.Function:
        """``F(x, u) -> x_next``: RK4 with zero-order hold, the MPC's prediction model."""
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        if self.discrete_dynamics is not None:
            xn = ca.vertcat(*ca.vertsplit(ca.vertcat(self.discrete_dynamics(x, u, self.params))))
        else:
            xn = rk4(self.xdot, x, u, self.dt, self.substeps)
        return ca.Function("F", [x, u], [xn], ["x", "u"], ["x_next"])

    def discrete_expression(self, x: object, u: object, params: Mapping[str, object] | None = None) -> object:
        """``F(x, u)`` as a CasADi expression with ``params`` replacing some of :attr:`params`
        (values may be CasADi symbols: a parametric prediction model, :meth:`parametric_discrete`)."""
        values = {**self.params, **(params or {})}
        if self.discrete_dynamics is not None:
            return ca.vertcat(*ca.vertsplit(ca.vertcat(self.discrete_dynamics(x, u, values))))

        def xdot(x_: object, u_: object) -> object:
            return ca.vertcat(*ca.vertsplit(ca.vertcat(self.dynamics(x_, u_, values))))

        return rk4(xdot, x, u, self.dt, self.substeps)

    def parametric_discrete(self, names: Sequence[str]) -> ca.Function:
        """``F(x, u, p) -> x_next``: the discrete map with the plant parameters ``names`` (keys of
        :attr:`params`, in order) as the entries of ``p`` instead of their values."""
        names = tuple(names)
        cache = self.__dict__.setdefault("_parametric_cache", {})
        if names not in cache:
            unknown = [n for n in names if n not in self.params]
            if unknown:
                from ampc.errors import PlantError

                raise PlantError(f"plant {self.name!r} has no parameter(s) {unknown}; known: {sorted(self.params)}")
            x, u, p = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu), ca.SX.sym("p", len(names))
            xn = self.discrete_expression(x, u, {n: p[i] for i, n in enumerate(names)})
            cache[names] = ca.Function("F_p", [x, u, p], [xn], ["x", "u", "p"], ["x_next"])
        return cache[names]

    def parametric_step(self, states: np.ndarray, controls: np.ndarray, params: np.ndarray,
                        names: Sequence[str]) -> np.ndarray:
        """:meth:`step` with per-row plant parameters: row ``i`` advances with ``params[i]``
        (``(n, len(names))``, the values of the plant parameters ``names``); the others keep their values."""
        states = np.atleast_2d(np.asarray(states, dtype=float))
        controls = np.atleast_2d(np.asarray(controls, dtype=float))
        names = tuple(names)
        if not names:
            return self.step(states, controls)
        params = np.asarray(params, dtype=float).reshape(len(states), len(names))
        out = self.parametric_discrete(names)(states.T, controls.T, params.T)
        return np.asarray(out).T.reshape(states.shape)

    @cached_property
    def _jacobians(self) -> ca.Function:
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        xn = self.discrete(x, u)
        return ca.Function("AB", [x, u], [ca.jacobian(xn, x), ca.jacobian(xn, u)])

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """Advance a batch: ``states`` (n, nx), ``controls`` (n, nu) -> next states (n, nx)."""
        states = np.atleast_2d(np.asarray(states, dtype=float))
        controls = np.atleast_2d(np.asarray(controls, dtype=float))
        # CasADi evaluates a Function column-wise when given horizontally stacked inputs.
        out = self.discrete(states.T, controls.T)
        return np.asarray(out).T.reshape(states.shape)

    def linearise(
        self, x: Sequence[float] | None = None, u: Sequence[float] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Discrete-time Jacobians ``(A, B)`` of ``F`` at ``(x, u)`` (default: the origin)."""
        x = np.zeros(self.nx) if x is None else np.asarray(x, dtype=float)
        u = np.zeros(self.nu) if u is None else np.asarray(u, dtype=float)
        a, b = self._jacobians(x, u)
        return np.asarray(a), np.asarray(b)

    def with_mismatch(self, *, substeps: int | None = None, **params: float) -> "Plant":
        """A copy with other sub-steps or parameter values (simulator-vs-model mismatch)."""
        unknown = set(params) - set(self.params)
        if unknown:
            from ampc.errors import PlantError

            raise PlantError(
                f"plant {self.name!r} has no parameter(s) {sorted(unknown)}; "
                f"known: {sorted(self.params)}"
            )
        new_params = {**self.params, **params}
        return dataclasses.replace(
            self, params=new_params, substeps=self.substeps if substeps is None else substeps
        )

    def with_previous_control(self) -> "Plant":
        """This plant with its previous control as more states (an input-rate term's ``u_{-1}``).

        States ``(x, u_prev)``, named ``<control>_prev`` with the controls' units and bounds as
        their box; the discrete map is ``(F(x, u), u)``.  The target set leaves ``u_prev`` free.
        """
        if self.discrete_dynamics is not None and isinstance(self.discrete_dynamics, PreviousControl):
            return self
        prev = previous_control_names(self.control_names)
        clash = set(prev) & set(self.state_names)
        if clash:
            from ampc.errors import PlantError

            raise PlantError(f"plant {self.name!r} already has states named {sorted(clash)}")
        reach = np.max(np.abs(self.control_bounds), axis=1)  # the target set leaves u_prev free
        return dataclasses.replace(
            self, state_names=self.state_names + prev, state_units=self.state_units + self.control_units,
            state_box=np.vstack([self.state_box, self.control_bounds]),
            dynamics=PreviousControl(self, continuous=True), discrete_dynamics=PreviousControl(self),
            cost_q=None if self.cost_q is None else tuple(self.cost_q) + (0.0,) * self.nu,
            target_set=tuple(self.target_set) + tuple(float(h) for h in reach),
            target_centre=None if self.target_centre is None else tuple(self.target_centre) + (0.0,) * self.nu,
        )

    @property
    def base_nx(self) -> int:
        """States of the physical plant (without an augmentation's previous controls)."""
        aug = self.discrete_dynamics
        return aug.plant.nx if isinstance(aug, PreviousControl) else self.nx

    def __getstate__(self) -> dict:
        # Drop cached CasADi functions: they are rebuilt on first use in the other process.
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def __setstate__(self, state: dict) -> None:
        for key, value in state.items():
            object.__setattr__(self, key, value)

    def describe(self) -> dict:
        """A JSON-ready description (for manifests, sidecars and ``ampc plants``)."""
        return {
            "name": self.name,
            "states": [
                {"name": n, "unit": un, "low": float(lo), "high": float(hi)}
                for n, un, (lo, hi) in zip(self.state_names, self.state_units, self.state_box)
            ],
            "controls": [
                {"name": n, "unit": un, "low": float(lo), "high": float(hi)}
                for n, un, (lo, hi) in zip(self.control_names, self.control_units, self.control_bounds)
            ],
            "dt": self.dt,
            "target_set": list(self.target_set),
            **({"target_centre": list(self.target_centre)} if self.target_centre is not None else {}),
            "substeps": self.substeps,
            "params": dict(self.params),
        }


def previous_control_names(control_names: Sequence[str]) -> tuple[str, ...]:
    """The names of the previous-control states of :meth:`Plant.with_previous_control`: ``<control>_prev``."""
    return tuple(f"{c}_prev" for c in control_names)


class PreviousControl:
    """The dynamics of a plant augmented with its previous control (picklable, unlike a lambda).

    Discrete (default): ``(x, u_prev), u -> (F(x, u), u)``.  ``continuous=True``: ``(f(x, u), 0)``,
    only for :meth:`Plant.xdot`; the augmented plant's map is the discrete one.
    """

    def __init__(self, plant: Plant, *, continuous: bool = False) -> None:
        self.plant, self.continuous = plant, continuous
        inner = getattr(plant.dynamics, "__qualname__", "")
        #: identifies the dynamics in cache keys (which read ``__qualname__``)
        self.name = self.__qualname__ = f"PreviousControl[{'continuous' if continuous else 'discrete'}]({inner})"

    def __call__(self, x: object, u: object, params: Mapping[str, float]) -> object:
        nx = self.plant.nx
        if self.continuous:
            return ca.vertcat(self.plant.xdot(x[:nx], u), ca.DM.zeros(self.plant.nu))
        # a parametric prediction model (symbols), or other values (with_mismatch of the augmented plant)
        if any(isinstance(v, (ca.SX, ca.MX)) for v in params.values()) or dict(params) != self.plant.params:
            return ca.vertcat(self.plant.discrete_expression(x[:nx], u, params), u)
        return ca.vertcat(self.plant.discrete(x[:nx], u), u)
