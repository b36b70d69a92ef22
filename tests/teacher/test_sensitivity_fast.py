"""The fast sensitivity computation (``ampc.teacher.sensitivity.KKTSensitivity``: active variable
bounds eliminated, banded LU, compiled functions, positions cached per active set) against the
previous implementation (``tests/teacher/sensitivity_reference.py``): the same jacobians to 1e-9
relative, the same degenerate flags and reasons, on random bicycle states inside and outside the
box, on a parametric OCP's ``du/dp``, and on small NLPs made to be degenerate in each way."""

import re

import casadi as ca
import numpy as np
import pytest

from ampc.data import sample_initial_states, sample_parameters
from ampc.ocp import OCP, Parameter
from ampc.plants import make_bicycle
from ampc.teacher import MPCConfig, MPCTeacher
from ampc.teacher.jit import find_compiler
from ampc.teacher.problem import NLP
from ampc.teacher.sensitivity import KKTSensitivity, Sensitivity
from tests.teacher.sensitivity_reference import ReferenceSensitivity

TOL = 1e-9


def _category(reason: str) -> str:
    """A reason without the residual's value (its last digits are rounding)."""
    return reason.split(" (residual")[0]


def _kind(reason: str) -> str:
    """A reason without its numbers: which kind of degeneracy."""
    return re.sub(r"^\d+ ", "", _category(reason))


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    """``max |a - b| / max |b|`` (``b`` of a saturated control can be all zero: at least 1e-6)."""
    return float(np.abs(a - b).max(initial=0.0) / max(np.abs(b).max(initial=0.0), 1e-6))


def _assert_same(fast: Sensitivity, reference: Sensitivity) -> None:
    assert fast.degenerate == reference.degenerate, (fast.reason, reference.reason)
    assert _category(fast.reason) == _category(reference.reason)
    assert fast.active_set == reference.active_set
    assert fast.jacobian_state.shape == reference.jacobian_state.shape
    assert fast.jacobian_param.shape == reference.jacobian_param.shape
    if reference.degenerate:
        assert np.isnan(fast.jacobian_state).all() and np.isnan(fast.jacobian_param).all()
    else:
        assert _relative(fast.jacobian_state, reference.jacobian_state) <= TOL
        assert _relative(fast.jacobian_param, reference.jacobian_param) <= TOL


def _pair(teacher: MPCTeacher) -> tuple[KKTSensitivity, ReferenceSensitivity]:
    prob = teacher.problem
    fast = KKTSensitivity(prob.full, prob.nx, prob.n_params, prob.u_index[0], name=teacher.plant.name)
    return fast, ReferenceSensitivity(prob.full, prob.nx, prob.n_params, prob.u_index[0])


@pytest.fixture(scope="module")
def teacher(bicycle):
    return MPCTeacher(bicycle, MPCConfig())


def test_equals_the_reference_on_random_states_inside_and_outside(teacher, bicycle):
    fast, reference = _pair(teacher)
    states = np.concatenate([sample_initial_states(bicycle, 60, region, np.random.default_rng(7))
                             for region in ("inside", "outside")])
    par = np.zeros(0)
    compared, sets, bound_fixed = 0, set(), 0
    for x in states:
        sol = teacher.solve(x)
        if not sol.success:
            continue
        w = teacher._full_vector(sol.states, sol.controls, par)
        here = fast(w, x, par)
        _assert_same(here, reference(w, x, par))
        again = fast(w, x, par)  # its active set's positions from the cache now
        assert again.active_set == here.active_set and again.reason == here.reason
        np.testing.assert_array_equal(again.jacobian_state, here.jacobian_state)
        compared += 1
        sets.add(here.active_set)
        bound_fixed += not here.degenerate and any(i < 0 and -1 - i >= reference.ng for i in here.active_set)
    assert compared >= 100
    assert len(sets) >= 20  # many active sets, not one
    assert bound_fixed >= 50  # the eliminated bounds are there to eliminate


def test_equals_the_reference_away_from_solutions(teacher, bicycle):
    """Points that are not solutions, or whose constraints sit near a bound, are flagged alike."""
    fast, reference = _pair(teacher)
    rng = np.random.default_rng(3)
    par = np.zeros(0)
    kinds = set()
    for x in sample_initial_states(bicycle, 12, "inside", rng):
        sol = teacher.solve(x)
        w = teacher._full_vector(sol.states, sol.controls, par)
        near = w.copy()
        slack = np.flatnonzero(np.isclose(reference.lower[reference.ng:], 0) & (np.abs(w) < 1e-7))[0]
        near[slack] = 1e-5  # between active_tol and near_tol of its bound
        moved = w + 1e-3 * rng.standard_normal(len(w)) * (np.abs(w) > 1e-3)
        for point in (near, moved):
            fast_s, ref_s = fast(point, x, par), reference(point, x, par)
            _assert_same(fast_s, ref_s)
            kinds.add(_kind(ref_s.reason))
    assert {"constraints near their bounds, not active", "not a KKT point of its active set"} <= kinds


def test_the_double_integrators_kink_is_flagged_alike(double_integrator):
    """Where a control just reaches its bound (a zero multiplier), and on both sides of it."""
    teacher = MPCTeacher(double_integrator, MPCConfig(solver="ipopt"), sensitivities=True)
    d = np.array([1.0, 0.0, 0.0, 0.0])
    small = teacher.label((0.2 * d)[None])
    kink = 0.2 + (-10 - small.controls[0, 0]) / (small.jacobian_state[0] @ d)[0]
    fast, reference = _pair(teacher)
    flags = []
    for x in (0.99 * kink * d, kink * d, 1.01 * kink * d):
        sol = teacher.solve(x)
        w = teacher._full_vector(sol.states, sol.controls, np.zeros(0))
        s = fast(w, x, np.zeros(0))
        _assert_same(s, reference(w, x, np.zeros(0)))
        flags.append(s.degenerate)
    assert flags == [False, True, False]


def test_parametric_ocp_parameter_jacobian_equals_the_reference():
    ocp = OCP(make_bicycle(), horizon=10, parameters=(Parameter("v_r", 0.5, 1.5),))
    teacher = MPCTeacher(ocp, MPCConfig(jit=False))
    fast, reference = _pair(teacher)
    rng = np.random.default_rng(11)
    states = np.concatenate([sample_initial_states(ocp.plant, 20, region, rng) for region in ("inside", "outside")])
    params = sample_parameters(ocp.parameters, len(states), rng)
    differentiated = 0
    for x, p in zip(states, params):
        sol = teacher.solve(x, p)
        if not sol.success:
            continue
        w = teacher._full_vector(sol.states, sol.controls, p)
        s = fast(w, x, p)
        assert s.jacobian_param.shape == (2, 1)
        _assert_same(s, reference(w, x, p))
        differentiated += not s.degenerate and np.abs(s.jacobian_param).max() > 1e-3
    assert differentiated >= 20  # the speed moves the labels


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
def test_compiled_and_interpreted_functions_give_the_same_numbers(teacher, bicycle):
    prob = teacher.problem
    compiled = KKTSensitivity(prob.full, prob.nx, prob.n_params, prob.u_index[0], jit=True, name="bicycle")
    interpreted = KKTSensitivity(prob.full, prob.nx, prob.n_params, prob.u_index[0], jit=False)
    assert compiled.compiled and not interpreted.compiled
    for x in sample_initial_states(bicycle, 8, "outside", np.random.default_rng(5)):
        sol = teacher.solve(x)
        w = teacher._full_vector(sol.states, sol.controls, np.zeros(0))
        a, b = compiled(w, x, np.zeros(0)), interpreted(w, x, np.zeros(0))
        assert a.degenerate == b.degenerate and a.active_set == b.active_set
        np.testing.assert_array_equal(a.jacobian_state, b.jacobian_state)


def _toy(g: list, lbg: list, ubg: list, f=None, lbx=(-10.0, -10.0), ubx=(10.0, 10.0)) -> NLP:
    """An NLP in w = (u0, u1) with the parameter vector (x0, sigma)."""
    w, p = ca.SX.sym("w", 2), ca.SX.sym("p", 2)
    objective = (w[0] - p[0]) ** 2 + w[1] ** 2 if f is None else f(w, p)
    g_expr = ca.vertcat(*[gi(w, p) for gi in g])
    return NLP({"x": w, "p": p, "f": objective, "g": g_expr}, list(lbx), list(ubx), lbg, ubg,
               [lo == hi for lo, hi in zip(lbg, ubg)])


@pytest.mark.parametrize("case", ["dependent", "singular", "too many", "wrong sign", "not a KKT point", "regular",
                                  "bound"])
def test_degenerate_cases_of_small_nlps_are_flagged_alike(case):
    x0 = np.array([0.5])
    if case == "dependent":  # the same active equality twice: LICQ fails
        nlp = _toy([lambda w, p: w[0] + w[1] - p[0], lambda w, p: w[0] + w[1] - p[0]], [0.0, 0.0], [0.0, 0.0])
        point, reason = np.array([0.5, 0.0]), "linearly dependent active constraints"
    elif case == "singular":  # u1 neither in f nor in an active constraint: H singular there
        nlp = _toy([lambda w, p: w[0] - p[0]], [0.0], [0.0], f=lambda w, p: (w[0] - p[0]) ** 2)
        point, reason = np.array([0.5, 0.0]), "singular KKT matrix"
    elif case == "too many":  # three equalities in two variables
        nlp = _toy([lambda w, p: w[0] - p[0], lambda w, p: w[1], lambda w, p: w[0] + w[1] - p[0]],
                   [0.0] * 3, [0.0] * 3)
        point, reason = np.array([0.5, 0.0]), "more active constraints than variables"
    elif case == "wrong sign":  # u0 <= 1 active at u0 = 1 although the minimum 0.5 lies inside
        nlp = _toy([lambda w, p: w[0]], [-10.0], [1.0])
        point, reason = np.array([1.0, 0.0]), "active inequalities with a zero or wrong-signed multiplier"
    elif case == "not a KKT point":  # the gradient (0.2, 0) and nothing active
        nlp = _toy([lambda w, p: w[0]], [-10.0], [1.0])
        point, reason = np.array([0.6, 0.0]), "not a KKT point of its active set"
    elif case == "regular":  # u0 + u1 >= 1 active with a positive multiplier
        nlp = _toy([lambda w, p: w[0] + w[1]], [1.0], [10.0])
        point, reason = np.array([0.75, 0.25]), ""
    else:  # the bound u1 >= 0.2 active: eliminated, its multiplier from its stationarity row
        nlp = _toy([lambda w, p: w[0] - w[1]], [-10.0], [10.0], lbx=(-10.0, 0.2))
        point, reason = np.array([0.5, 0.2]), ""
    fast = KKTSensitivity(nlp, 1, 0, np.array([0, 1]), jit=False)
    reference = ReferenceSensitivity(nlp, 1, 0, np.array([0, 1]))
    s = fast(point, x0, np.zeros(0))
    _assert_same(s, reference(point, x0, np.zeros(0)))
    assert _kind(s.reason) == reason and s.degenerate == bool(reason)
