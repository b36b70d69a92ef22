"""examples/quadrotor.py: the Crazyflie in deviations from hover, its hover and setpoint MPCs."""

import casadi as ca
import numpy as np
import pytest

from ampc.teacher import MPCConfig
from examples.quadrotor import (CRAZYFLIE, HORIZON, make_plant, make_setpoint_teacher, make_teacher,
                                quadrotor_dynamics)

pytestmark = pytest.mark.xdist_group("quadrotor")


@pytest.fixture(scope="module")
def plant():
    return make_plant()


def test_hover_with_zero_control_is_an_equilibrium_and_the_bounds_are_the_motors(plant):
    assert (plant.nx, plant.nu) == (12, 4)
    np.testing.assert_array_equal(np.asarray(plant.continuous(np.zeros(12), np.zeros(4))).ravel(), np.zeros(12))
    # u = -1 is every motor off: free fall; the upper bound is f_max per motor
    off = np.asarray(plant.continuous(np.zeros(12), -np.ones(4))).ravel()
    np.testing.assert_allclose(off[5], -CRAZYFLIE["g"])
    hover = CRAZYFLIE["m"] * CRAZYFLIE["g"] / 4
    np.testing.assert_allclose(hover * (1 + plant.u_high), CRAZYFLIE["f_max"])
    assert np.all(plant.u_low == -1.0)
    # the equilibrium holds at any position and heading (the deviations of a hover elsewhere)
    x = np.zeros(12)
    x[[0, 1, 2, 8]] = [0.3, -0.7, 0.5, 0.4]
    np.testing.assert_allclose(np.asarray(plant.continuous(x, np.zeros(4))).ravel(), 0, atol=1e-15)


def test_rotor_thrust_differences_give_the_right_torques(plant):
    """More thrust on the left rotors (3, 4) rolls right-side down (+roll about x forward); on the
    back rotors (2, 3) pitches the nose down (+pitch about y left), which accelerates forward."""
    u = np.array([-0.1, -0.1, 0.1, 0.1])
    xdot = np.asarray(plant.continuous(np.zeros(12), u)).ravel()
    assert xdot[9] > 0 and abs(xdot[10]) < 1e-12 and abs(xdot[11]) < 1e-12
    u = np.array([-0.1, 0.1, 0.1, -0.1])
    xdot = np.asarray(plant.continuous(np.zeros(12), u)).ravel()
    assert xdot[10] > 0 and abs(xdot[9]) < 1e-12
    x = np.zeros(12)
    x[7] = 0.2  # pitched: thrust has a +x component
    assert np.asarray(plant.continuous(x, np.zeros(4))).ravel()[3] > 0


def test_the_linearisation_at_hover_is_stabilisable_and_lqr_stabilises_it(plant, is_stabilisable):
    a, b = plant.linearise()
    assert np.abs(np.linalg.eigvals(a)).max() >= 1 - 1e-9  # integrators: not stable by itself
    assert is_stabilisable(a, b)
    teacher = make_teacher(MPCConfig(solver="ipopt", jit=False), horizon=5)
    assert np.abs(np.linalg.eigvals(a - b @ teacher.ocp.lqr_gain)).max() < 1


def test_hover_labels_match_an_independent_ipopt_solve(plant, reference):
    """The example's teacher (IPOPT on ampc's problem) and the fast fatrop path give the first
    control of the OCP written in tests/examples/conftest.py, solved by IPOPT from the same guess."""
    horizon = 10
    rng = np.random.default_rng(3)
    states = rng.uniform(plant.state_low, plant.state_high, (4, 12)) * 0.6
    teacher = make_teacher(MPCConfig(solver="ipopt", jit=False), horizon=horizon)
    labels = teacher.label(states)
    assert labels.success.all()
    fast = make_teacher(MPCConfig(jit=False), horizon=horizon).label(states[:2])
    assert fast.success.all()
    for i, x in enumerate(states):
        u0, _ = reference(plant, x, horizon, plant.cost_q, plant.cost_r)
        np.testing.assert_allclose(labels.controls[i], u0, atol=1e-5)
        if i < 2:
            np.testing.assert_allclose(fast.controls[i], u0, atol=1e-5)


def test_the_setpoint_label_flies_to_p_ref(reference):
    """The setpoint OCP's labels drive the quadrotor from hover at the origin to p_ref (and its
    first label equals the independent solve around the target (p_ref, 0, ..., 0))."""
    teacher = make_setpoint_teacher(MPCConfig(solver="ipopt", jit=False), horizon=HORIZON)
    plant = teacher.plant
    assert teacher.ocp.parameter_names == ("x_ref", "y_ref", "z_ref")
    assert [(p.low, p.high) for p in teacher.ocp.parameters] == [(-0.5, 0.5)] * 3
    p_ref = np.array([[0.4, -0.3, 0.25]])
    x = np.zeros((1, 12))
    first = teacher.label(x, p_ref)
    u0, _ = reference(plant, x[0], HORIZON, plant.cost_q, plant.cost_r, target=np.r_[p_ref[0], np.zeros(9)])
    np.testing.assert_allclose(first.controls[0], u0, atol=1e-5)
    assert first.controls[0].sum() > 0  # climbs: more total thrust than hover
    for _ in range(50):  # 2 s
        x = plant.step(x, teacher.label(x, p_ref).controls)
    np.testing.assert_allclose(x[0, :3], p_ref[0], atol=0.05)
    assert np.abs(x[0, 3:6]).max() < 0.1 and np.abs(x[0, 6:8]).max() < 0.05
    # the same start with another p_ref goes elsewhere: the parameter is what is tracked
    other = teacher.label(np.zeros((1, 12)), -p_ref).controls[0]
    assert other.sum() < 0


def test_the_dynamics_accept_mx_symbols():
    """Written with CasADi operations only: the same function in MX (as a parametric model would)."""
    x, u = ca.MX.sym("x", 12), ca.MX.sym("u", 4)
    f = ca.Function("f", [x, u], [quadrotor_dynamics(x, u, CRAZYFLIE)])
    np.testing.assert_allclose(np.asarray(f(np.zeros(12), np.zeros(4))).ravel(), 0, atol=1e-15)
