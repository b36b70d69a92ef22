"""examples/chain_mass.py: acados' chain of masses in deviations from rest, its MPC and wall."""

import dataclasses

import numpy as np
import pytest

from ampc.errors import AmpcError
from ampc.teacher import MPCConfig, MPCTeacher
from examples.chain_mass import SIZES, Y_WALL, make_ocp, make_plant, make_teacher, rest_position, wall_distance

pytestmark = pytest.mark.xdist_group("chain-mass")


@pytest.mark.parametrize("n_mass", SIZES)
def test_rest_is_an_equilibrium_with_acados_state_count(n_mass, is_stabilisable):
    plant = make_plant(n_mass)
    assert plant.nx == 3 * (2 * (n_mass - 2) + 1) == {3: 9, 4: 15, 5: 21, 6: 27}[n_mass] and plant.nu == 3
    assert np.abs(np.asarray(plant.continuous(np.zeros(plant.nx), np.zeros(3)))).max() < 1e-12
    # the rest position: the last mass at 6 L (n - 1) on the x axis, the others hanging below
    rest = rest_position(n_mass)
    M = n_mass - 2
    np.testing.assert_allclose(rest[3 * M:3 * M + 3], [6 * 0.033 * (n_mass - 1), 0, 0])
    assert np.all(rest[2:3 * M:3] < 0) and np.all(rest[1:3 * M:3] == 0)
    # moving the last mass moves the chain: zero control is not an equilibrium of every state
    x = np.zeros(plant.nx)
    x[3 * M] = 0.05
    assert np.abs(np.asarray(plant.continuous(x, np.zeros(3)))).max() > 0.1
    a, b = plant.linearise()
    assert is_stabilisable(a, b)


def test_other_sizes_are_refused_in_one_line():
    with pytest.raises(AmpcError, match="n_mass must be one of"):
        make_plant(7)


def test_labels_match_an_independent_ipopt_solve(reference):
    """Both the fast fatrop path and IPOPT on ampc's problem give the first control of the OCP
    written in tests/examples/conftest.py (its own RK4, Riccati weight and slacks)."""
    horizon = 10
    plant = make_plant(3)
    rng = np.random.default_rng(5)
    states = rng.uniform(plant.state_low, plant.state_high, (4, plant.nx))
    fast = make_teacher(MPCConfig(jit=False), n_mass=3, horizon=horizon).label(states)
    ipopt = make_teacher(MPCConfig(solver="ipopt", fallback=None, jit=False), n_mass=3, horizon=horizon).label(states)
    assert fast.success.all() and ipopt.success.all()
    for i, x in enumerate(states):
        u0, _ = reference(plant, x, horizon, plant.cost_q, plant.cost_r)
        np.testing.assert_allclose(ipopt.controls[i], u0, atol=1e-6)
        np.testing.assert_allclose(fast.controls[i], u0, atol=1e-5)


def test_the_mpc_keeps_its_predicted_states_off_the_wall():
    """From states moving towards the wall (every free mass at rest height at -0.3 m/s in y, or
    1 cm from the wall at -0.1 m/s), the MPC's predicted states x_1..x_N stay at the wall's side;
    the same OCP without the wall predicts through it, so the wall is what holds them.  (The wall
    is soft: from an inside start at -0.5 m/s an intermediate mass, moved only through its
    springs, cannot stop in time, and the prediction crosses it.)"""
    n_mass, horizon = 4, 10
    plant = make_plant(n_mass)
    M = n_mass - 2
    starts = np.zeros((2, plant.nx))
    starts[1, 1:3 * (M + 1):3] = Y_WALL + 0.01
    starts[0, 3 * (M + 1) + 1::3], starts[1, 3 * (M + 1) + 1::3] = -0.3, -0.1
    teacher = make_teacher(MPCConfig(jit=False), n_mass=n_mass, horizon=horizon)
    box = plant.state_box.copy()
    box[1:3 * (M + 1):3, 0] = -1.0
    free = MPCTeacher(dataclasses.replace(make_ocp(n_mass, horizon), plant=dataclasses.replace(plant, state_box=box)),
                      MPCConfig(jit=False))
    for x in starts:
        sol, loose = teacher.solve(x), free.solve(x)
        assert sol.success and loose.success
        assert wall_distance(plant, sol.states[1:]).min() > -1e-3
        assert wall_distance(plant, loose.states[1:]).min() < -0.01
    # and the closed loop from there stays off the wall too
    x = starts[:1]
    for _ in range(15):
        x = plant.step(x, teacher.label(x).controls)
        assert wall_distance(plant, x)[0] > -1e-3
