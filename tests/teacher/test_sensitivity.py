"""Sensitivities of the labels (du0*/dx0, du0*/dp) against central finite differences of the
labels themselves, on the fast path (fatrop: presolve and refine) and on IPOPT; a degenerate
active set is flagged and gets no derivative."""

import numpy as np
import pytest

from ampc.data import sample_initial_states
from ampc.ocp import OCP, Parameter
from ampc.teacher import Labels, MPCConfig, MPCTeacher, lqr

H = 1e-6
TOL = 1e-4


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


def _finite_differences(teacher, x, params=None):
    """Central differences of the labels in x (and in params), with the active sets met."""
    nx = len(x)
    jx, sets = np.zeros((teacher.plant.nu, nx)), []
    for i in range(nx):
        e = np.zeros(nx)
        e[i] = H
        plus, minus = teacher.solve(x + e, params), teacher.solve(x - e, params)
        sets += [teacher.sensitivity(x + e, plus, params).active_set, teacher.sensitivity(x - e, minus, params).active_set]
        jx[:, i] = (plus.control - minus.control) / (2 * H)
    return jx, sets


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_state_jacobian_matches_finite_differences(bicycle, solver):
    teacher = MPCTeacher(bicycle, MPCConfig(solver=solver, fallback=None if solver == "ipopt" else "ipopt"),
                         sensitivities=True)
    states = sample_initial_states(bicycle, 12, "inside", np.random.default_rng(0))
    labels = teacher.label(states)
    assert labels.success.all()
    assert labels.jacobian_state.shape == (12, 2, 4) and labels.jacobian_param.shape == (12, 2, 0)
    assert labels.sensitivity_degenerate.shape == (12,)
    stages, compared = set(), 0
    for x, jac, degenerate in zip(states, labels.jacobian_state, labels.sensitivity_degenerate):
        sol = teacher.solve(x)
        here = teacher.sensitivity(x, sol)
        if degenerate:
            assert np.isnan(jac).all()
            continue
        fd, sets = _finite_differences(teacher, x)
        if any(s != here.active_set for s in sets):
            continue  # the active set changes within h: no derivative to compare
        assert _relative(jac, fd) <= TOL, (sol.stage, jac, fd)
        stages.add(sol.stage)
        compared += 1
    assert compared >= 8
    if solver == "fatrop":  # the fast path's labels: presolve steps and the refine step
        assert {"unbounded", "presolve", "refine"} <= stages
    else:
        assert stages == {"full"}


def test_parameter_jacobian_matches_finite_differences(bicycle):
    def cost(x, u, p):
        return 10 * (x[0] - p[0]) ** 2 + x[1] ** 2 + x[2] ** 2 + x[3] ** 2 + 0.01 * (u[0] ** 2 + u[1] ** 2)

    def terminal(x, p):
        return 10 * ((x[0] - p[0]) ** 2 + x[1] ** 2 + x[2] ** 2 + x[3] ** 2)

    ocp = OCP(bicycle, horizon=10, stage_cost=cost, terminal_cost=terminal,
              parameters=(Parameter("y_ref", -1.0, 1.0, unit="m", nominal=0.0),))
    teacher = MPCTeacher(ocp, MPCConfig(solver="ipopt", jit=False, fallback=None), sensitivities=True)
    x, p = np.array([0.5, 0.1, -0.1, 0.0]), np.array([0.3])
    labels = teacher.label(x[None], p[None])
    assert not labels.sensitivity_degenerate[0]
    plus, minus = teacher.solve(x, p + H), teacher.solve(x, p - H)
    fd = ((plus.control - minus.control) / (2 * H))[:, None]
    assert np.abs(fd).max() > 1e-2  # the reference moves the label
    assert _relative(labels.jacobian_param[0], fd) <= TOL
    fdx, _ = _finite_differences(teacher, x, p)
    assert _relative(labels.jacobian_state[0], fdx) <= TOL


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_a_degenerate_active_set_is_flagged_not_differentiated(double_integrator, solver):
    """Where the first control just reaches its bound, the bound is active with a zero multiplier:
    the label map has a kink there.  Away from it the derivative is -K of the LQR (no constraint
    active) or zero in the saturated control (its bound strictly active)."""
    teacher = MPCTeacher(double_integrator, MPCConfig(solver=solver), sensitivities=True)
    k, _ = lqr(double_integrator, teacher.q, teacher.r)
    d = np.array([1.0, 0.0, 0.0, 0.0])
    small = teacher.label((0.2 * d)[None])
    np.testing.assert_allclose(small.jacobian_state[0], -k, atol=1e-6)
    # the label is linear up to the kink: where its linear extension reaches a1's bound -10
    kink = 0.2 + (-10 - small.controls[0, 0]) / (small.jacobian_state[0] @ d)[0]
    states = np.array([0.99 * kink * d, kink * d, 1.01 * kink * d])
    labels = teacher.label(states)
    assert labels.success.all()
    assert list(labels.sensitivity_degenerate) == [False, True, False]
    assert np.isnan(labels.jacobian_state[1]).all()
    np.testing.assert_allclose(labels.jacobian_state[0], -k, atol=1e-6)
    np.testing.assert_allclose(labels.jacobian_state[2][0], 0, atol=1e-9)  # a1 saturated: strictly active
    assert teacher.sensitivity(states[1], teacher.solve(states[1])).reason


def test_labels_without_sensitivities_carry_none(double_integrator):
    plain = MPCTeacher(double_integrator, MPCConfig())
    labels = plain.label(np.zeros((2, 4)))
    assert labels.jacobian_state is None and labels.sensitivity_degenerate is None
    both = Labels.concatenate([plain.with_sensitivities().label(np.zeros((1, 4))),
                               plain.with_sensitivities().label(np.ones((1, 4)) * 0.1)])
    assert both.jacobian_state.shape == (2, 2, 4)
    assert plain.with_sensitivities().fingerprint() != plain.fingerprint()
    assert MPCTeacher.shared(double_integrator, sensitivities=True).fingerprint() == plain.with_sensitivities().fingerprint()
