"""A user's do-mpc MPC as an ampc teacher: :func:`from_do_mpc`.

    mpc = do_mpc.controller.MPC(model)       # configured the do-mpc way, then
    mpc.setup()
    teacher = from_do_mpc(mpc, state_box=[[0.1, 2.0], ...])
    labels = teacher.label(states)           # one IPOPT solve of do-mpc's own NLP per state

**What a label is.**  The NLP is do-mpc's own (``mpc.S``, its bounds and constraint bounds, as
``setup()`` built them: same discretisation, scaling, soft constraints, solver options).  For
each state the adapter fills do-mpc's parameter vector exactly as ``make_step`` does (``_x0`` the
state, ``_u_prev`` the previous control, ``_p`` from ``p_fun`` evaluated once, at ``mpc.t0``
when ``from_do_mpc`` is called, or from its ``params``: one value per parameter; time-varying
parameters are refused) and
starts the solver from the guess ``set_initial_guess()`` makes after ``mpc.x0 = x`` (and, with
an input-rate term, ``mpc.u0 = u_prev``): every state, algebraic state and control of the
horizon set to ``x``, ``u0`` and ``z0``, slacks zero -- the rule of do-mpc's own
``AMPCSampler`` (open loop), and never the previous solve's solution or multipliers.  The label
is the first control ``_u[0]``, unscaled.

**The previous control.**  If the MPC penalises input changes (``set_rterm`` with a non-zero
factor, or an rterm expression), the label depends on ``u_prev``: the teacher's plant is then the
model's plant augmented with it (:meth:`ampc.plants.Plant.with_previous_control`, states named
``<input>_prev``), and a state is ``(x, u_prev)``.  Without one, ``u_prev`` and the control
guess are the MPC's ``u0`` when ``from_do_mpc`` was called (do-mpc's default: zero).

**Workers.**  do-mpc objects cannot be pickled (CasADi structures, closures for ``tvp_fun`` and
``p_fun``).  The adapter therefore does not keep the MPC: it keeps do-mpc's NLP as data -- the
nlpsol serialised by CasADi (``Function.serialize``: the NLP's expression graph and the solver's
options) and the numeric layout (bounds, where ``x0``/``u_prev`` go in the parameter vector,
which entries of the initial guess copy which variable, where the first control sits).  That
is :class:`DoMPCProblem`, a frozen dataclass of bytes and arrays; the teacher pickles as it and
rebuilds (deserialises the solver, about 0.05 s) once per worker process (the CSTR's: 0.27 MB).  Workers need CasADi,
not do-mpc.  The alternative, rebuilding the MPC from a ``module:function`` import path in
each worker, would tie a teacher to a module on disk and re-run ``setup()`` (seconds) per worker.

**The simulation plant.**  Names from the model (a vector variable ``pos`` of 2 entries gives
``pos_0``, ``pos_1``; do-mpc has no units, so ``state_units``/``control_units`` are optional),
``state_box`` from the user (do-mpc's state bounds are often partial or absent), control bounds
from the MPC's input bounds, ``dt = t_step``, the model's parameters ``_p`` as the plant's
``params`` (the NLP's values; ``with_mismatch`` changes them in the simulation alone).
Dynamics: a continuous model's right-hand side (``tvp`` fixed as in the NLP, ``w = 0``)
integrated by ampc's RK4 with ``substeps`` steps, where the MPC predicts with its orthogonal
collocation: the two one-step maps differ by their discretisation errors (measured in
``examples/cstr_do_mpc.py``); a discrete model's map is used as it is.
"""

from __future__ import annotations

import hashlib
import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np

from ampc.parallel.watchdog import StallConfig, watch
from ampc.plants import Plant
from ampc.teacher.base import Labels, SharedTeacher, TeacherError, non_finite_status


# ---------------------------------------------------------------------- picklable CasADi dynamics
class CasadiDynamics:
    """Plant dynamics from a serialised CasADi ``Function(x, u, p) -> value`` (picklable, unlike a closure).

    :param text: ``Function.serialize()`` of an SX function of ``(x, u, p)``.
    :param name: what the function is, for cache keys (a digest of ``text`` is appended).
    :param param_names: the plant parameters that make up ``p``, in order: a call reads their
        values (numbers, or CasADi symbols for a parametric model) from its ``params``.
    """

    def __init__(self, text: str, name: str, param_names: Sequence[str] = ()) -> None:
        self.text, self.param_names = text, tuple(param_names)
        digest = hashlib.sha256(repr((text, self.param_names)).encode()).hexdigest()[:16]
        #: identifies the dynamics in cache keys (ampc keys plants on their dynamics' qualname)
        self.__qualname__ = f"{name}[{digest}]"
        self.__module__ = __name__
        self._fn: ca.Function | None = None

    def __call__(self, x: object, u: object, params: Mapping[str, float]) -> object:
        if self._fn is None:
            self._fn = ca.Function.deserialize(self.text)
        p = ca.vertcat(*[params[n] for n in self.param_names]) if self.param_names else ca.DM.zeros(0)
        return self._fn(x, u, p)

    def __getstate__(self) -> dict:
        return {"text": self.text, "param_names": self.param_names, "__qualname__": self.__qualname__,
                "__module__": self.__module__}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._fn = None


# ---------------------------------------------------------------------- the NLP as data
@dataclass(frozen=True)
class DoMPCProblem:
    """do-mpc's NLP of one set-up MPC, as data (what a :class:`DoMPCTeacher` solves).

    :param solver: the nlpsol ``mpc.S``, serialised by CasADi and zlib-compressed.
    :param solver_name: the NLP solver (``"ipopt"``, or ``"bonmin"`` for integer inputs).
    :param lbx: lower bounds of the decision variables (do-mpc's ``_lb_opt_x``, scaled).
    :param ubx: upper bounds of the decision variables.
    :param lbg: lower bounds of the constraints.
    :param ubg: upper bounds of the constraints.
    :param p_template: the parameter vector with ``_tvp`` and ``_p`` as ``make_step`` sets them
        and zeros at ``_x0`` and ``_u_prev``.
    :param p_x0: positions of ``_x0`` (the state, unscaled) in the parameter vector.
    :param p_u_prev: positions of ``_u_prev`` (the previous control, unscaled).
    :param guess_source: per decision variable, which entry of ``(x, u, z)`` its initial guess
        copies (scaled by ``guess_scaling``), or ``-1`` for zero (slacks).
    :param guess_scaling: do-mpc's scaling of ``(x, u, z)`` (the guess is the value over it).
    :param u0: the control guess and ``u_prev`` when the MPC has no input-rate term.
    :param z0: the algebraic-state guess.
    :param u_first: positions of the first control ``_u[0, 0]`` among the decision variables.
    :param u_scaling: do-mpc's scaling of the controls (the label is the variable times it).
    :param input_rate: whether the NLP penalises input changes (``u_prev`` is part of the state).
    :param plant: the simulation plant of the model's states (without ``u_prev``).
    """

    solver: bytes
    solver_name: str
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    p_template: np.ndarray
    p_x0: np.ndarray
    p_u_prev: np.ndarray
    guess_source: np.ndarray
    guess_scaling: np.ndarray
    u0: np.ndarray
    z0: np.ndarray
    u_first: np.ndarray
    u_scaling: np.ndarray
    input_rate: bool
    plant: Plant = field(repr=False)

    def digest(self) -> str:
        h = hashlib.sha256()
        h.update(self.solver)
        h.update(self.solver_name.encode())
        for name in ("lbx", "ubx", "lbg", "ubg", "p_template", "p_x0", "p_u_prev", "guess_source", "guess_scaling",
                     "u0", "z0", "u_first", "u_scaling"):
            h.update(name.encode())
            h.update(np.ascontiguousarray(getattr(self, name), dtype=float).tobytes())
        h.update(repr((self.input_rate, self.plant.describe())).encode())
        from ampc.ocp import function_digest

        h.update(function_digest(self.plant.discrete).encode())  # the same in every process
        return h.hexdigest()


# ---------------------------------------------------------------------- the teacher
class DoMPCTeacher(SharedTeacher):
    """A do-mpc MPC's NLP as a teacher (build it with :func:`from_do_mpc`).

    :param problem: the NLP and its layout.
    :param name: a name for reports (the ``solver`` column says ``do-mpc:<nlp solver>``).
    """

    def __init__(self, problem: DoMPCProblem, *, name: str = "do-mpc") -> None:
        self._recipe = ((problem,), {"name": name})
        self.problem, self.name = problem, name
        self.plant = problem.plant.with_previous_control() if problem.input_rate else problem.plant
        self._solver = ca.Function.deserialize(zlib.decompress(problem.solver).decode())
        self._fingerprint: str | None = None
        #: the watchdog's times of one solve (:mod:`ampc.parallel.watchdog`): reported, then ended
        self.stall = StallConfig()

    @property
    def input_rate(self) -> bool:
        """Whether the label depends on the previous control (the states end with ``<input>_prev``)."""
        return self.problem.input_rate

    def initial_guess(self, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """do-mpc's ``set_initial_guess()`` after ``mpc.x0 = x`` (and ``mpc.u0 = u_prev`` with an
        input-rate term): the decision variables, scaled."""
        pb = self.problem
        u = u_prev if pb.input_rate else pb.u0
        values = np.concatenate([x, u, pb.z0]) / pb.guess_scaling
        return np.where(pb.guess_source >= 0, values[np.maximum(pb.guess_source, 0)], 0.0)

    def parameters(self, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """do-mpc's parameter vector as ``make_step(x)`` sets it."""
        pb = self.problem
        p = pb.p_template.copy()
        p[pb.p_x0] = x
        p[pb.p_u_prev] = u_prev if pb.input_rate else pb.u0
        return p

    def label(self, states: np.ndarray, params: np.ndarray | None = None) -> Labels:
        if params is not None:
            raise TeacherError(f"teacher {self.name!r} takes no parameters (the do-mpc MPC's are fixed); "
                               "call label(states) without params")
        pb, nx, nu = self.problem, self.problem.plant.nx, self.problem.plant.nu
        states = np.asarray(states, dtype=float)
        if states.ndim == 1:
            states = states[None, :]
        if states.ndim != 2 or states.shape[1] != self.plant.nx:
            raise TeacherError(f"teacher {self.name!r} labels states of {self.plant.nx} columns "
                               f"({', '.join(self.plant.state_names)}), got shape {states.shape}")
        n = len(states)
        out = Labels(controls=np.full((n, nu), np.nan), success=np.zeros(n, bool), status=np.empty(n, object),
                     iterations=np.full(n, -1, np.int64), solve_time_s=np.zeros(n), cost=np.full(n, np.nan),
                     solver=np.full(n, f"do-mpc:{pb.solver_name}", dtype=object))
        for i, s in enumerate(states):
            x, u_prev = s[:nx], (s[nx:] if pb.input_rate else pb.u0)
            bad = non_finite_status(self.plant, s)
            if bad is not None:  # the plant's (a simulation that diverged): no solve on it
                out.status[i] = bad
                continue
            t0 = time.perf_counter()
            try:
                with watch(f"teacher {self.name!r}", s, self.stall.limit_s, self.stall.report_after_s):
                    r = self._solver(x0=self.initial_guess(x, u_prev), p=self.parameters(x, u_prev),
                                     lbx=pb.lbx, ubx=pb.ubx, lbg=pb.lbg, ubg=pb.ubg)
            except RuntimeError as exc:  # a solver set to raise on failure (error_on_fail), or NaN input
                out.solve_time_s[i] = time.perf_counter() - t0
                out.status[i] = f"{pb.solver_name}:error:{str(exc).strip().splitlines()[-1][:80]}"
                continue
            wall = time.perf_counter() - t0
            stats = self._solver.stats()
            w = np.asarray(r["x"]).ravel()
            out.controls[i] = w[pb.u_first] * pb.u_scaling
            out.success[i] = bool(stats.get("success", False))
            raw = str(stats.get("return_status", "unknown"))
            out.status[i] = "ok" if out.success[i] else f"{pb.solver_name}:{raw}"
            out.iterations[i] = int(stats.get("iter_count", -1))
            out.solve_time_s[i] = wall
            out.cost[i] = float(r["f"])
        return out

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.label(states).controls

    def fingerprint(self) -> str:
        if self._fingerprint is None:
            self._fingerprint = hashlib.sha256(("do-mpc:" + self.problem.digest()).encode()).hexdigest()
        return self._fingerprint

    def describe(self) -> dict:
        pb = self.problem
        return {"kind": "do-mpc", "name": self.name, "plant": self.plant.name, "solver": pb.solver_name,
                "input_rate": pb.input_rate, "decision_variables": int(len(pb.lbx)),
                "constraints": int(len(pb.lbg)), "fingerprint": self.fingerprint()}


# ---------------------------------------------------------------------- from a do-mpc MPC
def _names(struct: Any) -> list[str]:
    """Scalar names of a do-mpc variable struct: ``C_a``, or ``pos_0``, ``pos_1`` for a vector."""
    parsed = [lab.strip("[]").split(",") for lab in struct.labels()]
    counts: dict[str, int] = {}
    for p in parsed:
        counts[p[0]] = counts.get(p[0], 0) + 1
    return [p[0] if counts[p[0]] == 1 else "_".join(p) for p in parsed]


def _positions(template: Any, key: tuple, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Where entry ``key`` of a CasADi struct lies in its flat vector, and which of its ``n``
    components each position holds (assign 1..n to a zero copy and read them back)."""
    num = template(0)
    num[key] = ca.DM(np.arange(1, n + 1, dtype=float))
    flat = np.asarray(num.cat).ravel()
    where = np.flatnonzero(flat)
    return where, flat[where].astype(int) - 1


def _slot(template: Any, key: tuple, n: int) -> np.ndarray:
    """The positions of a single (unrepeated) entry ``key`` of ``n`` components, in component order."""
    where, comp = _positions(template, key, n)
    return where[np.argsort(comp)]


def _units(given: Sequence[str] | None, n: int, what: str) -> tuple[str, ...]:
    if given is None:
        return ("",) * n
    if len(given) != n:
        raise TeacherError(f"{what} needs {n} entries, got {len(given)}")
    return tuple(str(u) for u in given)


def from_do_mpc(mpc: Any, *, state_box: Sequence[Sequence[float]], name: str | None = None,
                control_bounds: Sequence[Sequence[float]] | None = None, substeps: int = 1,
                state_units: Sequence[str] | None = None, control_units: Sequence[str] | None = None,
                params: Mapping[str, float] | None = None, **plant_options: Any) -> DoMPCTeacher:
    """A teacher that labels states with a configured do-mpc MPC's NLP (see the module's text).

    :param mpc: a ``do_mpc.controller.MPC`` after ``mpc.setup()``; later changes to it (bounds,
        settings) are not seen by the teacher: call ``from_do_mpc`` again.
    :param state_box: ``(nx, 2)`` training box of the model's states (without ``u_prev``).
    :param name: the plant's and the teacher's name (default: plant ``"do_mpc"``, teacher ``"do-mpc"``).
    :param control_bounds: ``(nu, 2)``, one finite ``[low, high]`` row per input: the simulation
        plant's control bounds, which the closed loop clips controls to, the policy saturates its
        outputs to and, with an input-rate term, the box of ``u_prev``.  Needed when an input of
        the MPC has no finite lower or upper bound; when given, they replace the MPC's input bounds
        in the plant even where those are finite, while the NLP keeps its own (default: the MPC's
        ``bounds['lower'/'upper', '_u', ...]``).
    :param substeps: RK4 steps per ``t_step`` of the simulation plant (continuous models).
    :param state_units: one unit per state (do-mpc has none; default ``""``).
    :param control_units: one unit per control.
    :param params: values of some of the model's parameters (``_p``, by scalar name such as
        ``damping`` or ``k_0``), replacing those ``p_fun`` gives at ``mpc.t0`` in the NLP and in
        the simulation plant (default: ``p_fun``'s, that is the values of
        ``set_uncertainty_values``).  Every parameter of the model becomes a plant parameter
        (``teacher.problem.plant.params``), so ``with_mismatch(name=value)`` simulates another value
        while the NLP keeps this one.
    :param plant_options: further :class:`ampc.plants.Plant` fields, of the model's states
        (without ``u_prev``): ``target_centre`` (one value per state: the centre of the target set
        an episode must end in; default the origin), ``target_set`` (one half-width per state around
        that centre; default 5% of each box half-width) and ``description``.  With an input-rate
        term the target set leaves ``u_prev`` free.
    """
    try:
        from do_mpc.controller import MPC
    except ImportError:
        raise TeacherError("from_do_mpc needs do-mpc: pip install 'ampc[do-mpc]'") from None
    if not isinstance(mpc, MPC):
        raise TeacherError(f"from_do_mpc takes a do_mpc.controller.MPC, got a {type(mpc).__name__}")
    if not mpc.flags.get("setup"):
        raise TeacherError("the do-mpc MPC is not set up: call mpc.setup() after configuring it, then from_do_mpc")
    model = mpc.model
    label = name or "do_mpc"
    if model.n_tvp > 0:
        raise TeacherError(f"the do-mpc model has time-varying parameters ({', '.join(_names(model._tvp))}), "
                           "which from_do_mpc does not support: make them constants or states of the model")
    if mpc.n_combinations > 1:
        raise TeacherError(f"the do-mpc MPC has uncertain parameters ({', '.join(_names(model._p))}) with "
                           f"{mpc.n_combinations} value combinations (robust multi-stage MPC), which from_do_mpc "
                           "does not support: give each one value (set_uncertainty_values(name=[value]))")
    if model.n_z > 0:
        raise TeacherError(f"the do-mpc model has algebraic states ({', '.join(_names(model._z))}), which "
                           "from_do_mpc does not support (the simulation plant is an ODE)")
    state_names, control_names = _names(model._x), _names(model._u)
    nx, nu = model.n_x, model.n_u
    box = np.asarray(state_box, dtype=float)
    if box.shape != (nx, 2):
        raise TeacherError(f"state_box must have shape ({nx}, 2), one [low, high] row per state of the do-mpc "
                           f"model ({', '.join(state_names)}), got {box.shape}")
    if control_bounds is None:
        ubox = np.column_stack([np.asarray(mpc._u_lb.cat).ravel(), np.asarray(mpc._u_ub.cat).ravel()])
        if not np.all(np.isfinite(ubox)):
            missing = [n for n, row in zip(control_names, ubox) if not np.all(np.isfinite(row))]
            raise TeacherError(f"the do-mpc MPC has no finite bounds on input(s) {', '.join(missing)}: set "
                               "mpc.bounds['lower'/'upper', '_u', name] or pass control_bounds=[[low, high], ...]")
    else:
        ubox = np.asarray(control_bounds, dtype=float)
        if ubox.shape != (nu, 2):
            raise TeacherError(f"control_bounds must have shape ({nu}, 2), got {ubox.shape}")
        if not np.all(np.isfinite(ubox)):
            raise TeacherError(f"control_bounds must be finite, one [low, high] row per input "
                               f"({', '.join(control_names)}), got {ubox.tolist()}")

    # the values make_step puts in the NLP's parameters: tvp and p from the MPC's functions
    tvp0, p0 = mpc.tvp_fun(mpc._t0), mpc.p_fun(mpc._t0)
    p_num = mpc._opt_p(0)
    p_num["_tvp"] = tvp0["_tvp"]
    p_num["_p"] = p0["_p"]
    p_x0, p_u_prev = _slot(mpc._opt_p, ("_x0",), nx), _slot(mpc._opt_p, ("_u_prev",), nu)
    p_template = np.asarray(p_num.cat, dtype=float).ravel()
    p_template[p_x0] = 0.0
    p_template[p_u_prev] = 0.0
    values = _parameter_values(model, p0, params)
    if values:  # the model's parameters: p_fun's values, or the given ones
        p_template[_slot(mpc._opt_p, ("_p", 0), model.n_p)] = list(values.values())

    # the initial guess of set_initial_guess(): x, u, z copied to every instance, slacks zero
    n_opt = mpc._opt_x.shape[0]
    source = np.full(n_opt, -1, dtype=np.int64)
    for key, offset, n in (("_x", 0, nx), ("_u", nx, nu), ("_z", nx + nu, model.n_z)):
        if n:
            where, comp = _positions(mpc._opt_x, (key,), n)
            source[where] = offset + comp
    scaling = np.concatenate([np.asarray(s.cat, dtype=float).ravel()
                              for s in (mpc._x_scaling, mpc._u_scaling, mpc._z_scaling)])
    u_first = _slot(mpc._opt_x, ("_u", 0, 0), nu)

    rterm = bool(mpc.flags.get("rterm_fun")) or bool(np.any(np.asarray(mpc.rterm_factor.cat) != 0))
    try:
        solver = zlib.compress(mpc.S.serialize().encode(), 6)
    except Exception as exc:
        raise TeacherError(f"the do-mpc MPC's solver cannot be serialised by CasADi ({type(exc).__name__}: {exc}); "
                           "a model with CasADi Callbacks or external functions cannot be sent to workers") from None
    plant = _plant(mpc, label, state_names, control_names, box, ubox, substeps,
                   _units(state_units, nx, "state_units"), _units(control_units, nu, "control_units"),
                   tvp0, values, plant_options)
    problem = DoMPCProblem(
        solver=solver, solver_name="bonmin" if mpc.flags.get("MINLP") else "ipopt",
        lbx=np.asarray(mpc._lb_opt_x.cat, dtype=float).ravel(), ubx=np.asarray(mpc._ub_opt_x.cat, dtype=float).ravel(),
        lbg=np.asarray(mpc.nlp_cons_lb, dtype=float).ravel(), ubg=np.asarray(mpc.nlp_cons_ub, dtype=float).ravel(),
        p_template=p_template, p_x0=p_x0, p_u_prev=p_u_prev,
        guess_source=source, guess_scaling=scaling, u0=np.asarray(mpc._u0.cat, dtype=float).ravel(),
        z0=np.asarray(mpc._z0.cat, dtype=float).ravel(), u_first=u_first,
        u_scaling=np.asarray(mpc._u_scaling.cat, dtype=float).ravel(), input_rate=rterm, plant=plant)
    return DoMPCTeacher(problem, name=name or "do-mpc")


def _parameter_values(model: Any, p0: Any, given: Mapping[str, float] | None) -> dict[str, float]:
    """The model's parameters ``_p`` by scalar name: ``p_fun``'s values with ``given`` replacing some."""
    names = _names(model._p) if model.n_p else []
    values = dict(zip(names, np.asarray(p0["_p", 0], dtype=float).ravel().tolist())) if names else {}
    if given is None:
        return values
    if not isinstance(given, Mapping):
        raise TeacherError(f"params must map parameter names to numbers, got a {type(given).__name__}")
    unknown = sorted(set(given) - set(values))
    if unknown:
        known = ", ".join(names) or "none"
        raise TeacherError(f"params names {', '.join(map(str, unknown))}, not a parameter (_p) of the do-mpc model "
                           f"(its parameters: {known}): use those names, or set_variable('_p', ...) in the model")
    for key, value in given.items():
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = float("nan")
        if not np.isfinite(number):
            raise TeacherError(f"params[{key!r}] must be a finite number, got {value!r}")
        values[key] = number
    return values


def _plant(mpc: Any, name: str, state_names: list[str], control_names: list[str], box: np.ndarray,
           ubox: np.ndarray, substeps: int, state_units: tuple[str, ...], control_units: tuple[str, ...],
           tvp0: Any, params: dict[str, float], options: dict) -> Plant:
    """The simulation plant of the do-mpc model: its right-hand side with tvp as in the NLP, w = 0,
    and the model's parameters ``_p`` as the plant's ``params`` (their values: the NLP's)."""
    model = mpc.model
    x, u, p = ca.SX.sym("x", model.n_x), ca.SX.sym("u", model.n_u), ca.SX.sym("p", len(params))
    tvp = np.asarray(tvp0["_tvp", 0], dtype=float).ravel() if model.n_tvp else ca.DM.zeros(0)
    rhs_fun = model._rhs_fun
    if rhs_fun.is_a("MXFunction"):  # an MX model: expand to SX, as ampc's plant maps are SX
        rhs_fun = rhs_fun.expand()
    rhs = rhs_fun(x, u, ca.DM.zeros(model.n_z), tvp, p, ca.DM.zeros(model.n_w))
    fn = ca.Function("rhs", [x, u, p], [rhs], ["x", "u", "p"], ["value"])
    dt, names = float(mpc.settings.t_step), tuple(params)
    fields: dict[str, Any] = dict(
        name=name, state_names=tuple(state_names), state_units=state_units, control_names=tuple(control_names),
        control_units=control_units, state_box=box, control_bounds=ubox, dt=dt, params=params,
        description=options.pop("description", f"a do-mpc model ({model.model_type}), t_step {dt}"))
    if model.model_type == "discrete":
        xdot = ca.Function("xdot", [x, u, p], [(rhs - x) / dt])
        fields.update(dynamics=CasadiDynamics(xdot.serialize(), f"{name}.difference_quotient", names),
                      discrete_dynamics=CasadiDynamics(fn.serialize(), f"{name}.do_mpc_discrete_rhs", names))
    else:
        fields.update(dynamics=CasadiDynamics(fn.serialize(), f"{name}.do_mpc_rhs", names), substeps=int(substeps))
    try:
        return Plant(**fields, **options)
    except TypeError as exc:
        raise TeacherError(f"from_do_mpc: {exc}") from None
