import casadi as ca
import numpy as np
import pytest

from ampc.errors import PlantError
from ampc.plants import Plant, load_plant


def hand_rk4_bicycle(x, u, dt=0.1, L=1.0, vr=1.0):
    """RK4 of SPEC section 1 written out by hand, independent of ampc's code."""

    def f(s):
        y, v, th, g = s
        return np.array([(vr + v) * np.sin(th), u[0], (vr + v) * g / L, u[1]])

    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_bicycle_rk4_matches_hand_computed_step(bicycle):
    x = np.array([0.5, -0.3, 0.4, -0.2])
    u = np.array([1.5, -2.0])
    np.testing.assert_allclose(bicycle.step(x[None], u[None])[0], hand_rk4_bicycle(x, u), rtol=0, atol=1e-14)
    # and one hand-checkable case: standing on the reference with no input stays put
    np.testing.assert_allclose(bicycle.step(np.zeros((1, 4)), np.zeros((1, 2))), 0.0)


def test_double_integrator_rk4_is_exact(double_integrator):
    x = np.array([1.0, 2.0, -1.0, 0.5])
    u = np.array([3.0, -4.0])
    dt = 0.1
    expected = np.array([1 + 2 * dt + 3 * dt**2 / 2, 2 + 3 * dt, -1 + 0.5 * dt - 4 * dt**2 / 2, 0.5 - 4 * dt])
    np.testing.assert_allclose(double_integrator.step(x[None], u[None])[0], expected, atol=1e-14)


@pytest.mark.parametrize("name", ["bicycle", "double_integrator"])
def test_vectorised_step_matches_casadi_map(name, rng):
    plant = load_plant(name)
    xs = rng.uniform(-3, 3, size=(257, plant.nx))
    us = rng.uniform(-10, 10, size=(257, plant.nu))
    batch = plant.step(xs, us)
    one_by_one = np.array([np.asarray(plant.discrete(x, u)).ravel() for x, u in zip(xs, us)])
    mapped = np.asarray(plant.discrete.map(len(xs))(xs.T, us.T)).T
    np.testing.assert_allclose(batch, one_by_one, atol=1e-13)
    np.testing.assert_allclose(batch, mapped, atol=1e-13)


def test_linearisation_matches_finite_differences(bicycle, rng):
    x0 = rng.uniform(-0.5, 0.5, 4)
    u0 = rng.uniform(-1, 1, 2)
    a, b = bicycle.linearise(x0, u0)
    eps = 1e-6
    fd_a = np.column_stack([(bicycle.step((x0 + eps * e)[None], u0[None]) - bicycle.step((x0 - eps * e)[None], u0[None]))[0] / (2 * eps) for e in np.eye(4)])
    fd_b = np.column_stack([(bicycle.step(x0[None], (u0 + eps * e)[None]) - bicycle.step(x0[None], (u0 - eps * e)[None]))[0] / (2 * eps) for e in np.eye(2)])
    np.testing.assert_allclose(a, fd_a, atol=1e-7)
    np.testing.assert_allclose(b, fd_b, atol=1e-7)


def test_model_mismatch_changes_the_step(bicycle):
    x = np.array([[0.5, 0.5, 0.5, 0.5]])
    u = np.zeros((1, 2))
    fine = bicycle.with_mismatch(substeps=10)
    longer = bicycle.with_mismatch(L=1.5)
    assert not np.allclose(longer.step(x, u), bicycle.step(x, u))
    np.testing.assert_allclose(fine.step(x, u), bicycle.step(x, u), atol=1e-5)  # RK4 is already accurate
    assert not np.array_equal(fine.step(x, u), bicycle.step(x, u))
    with pytest.raises(PlantError, match="no parameter"):
        bicycle.with_mismatch(mass=2.0)



def test_model_mismatch_reaches_a_plant_augmented_with_its_previous_control(bicycle):
    """with_mismatch of the augmented plant steps its physical states with the new values."""
    augmented = bicycle.with_previous_control()
    x, u = np.array([[0.5, 0.5, 0.5, 0.5, 0.1, -0.1]]), np.array([[0.3, 0.2]])
    longer = augmented.with_mismatch(L=1.5)
    np.testing.assert_allclose(longer.step(x, u)[:, :4], bicycle.with_mismatch(L=1.5).step(x[:, :4], u), atol=1e-12)
    np.testing.assert_array_equal(longer.step(x, u)[:, 4:], u)
    assert not np.allclose(longer.step(x, u), augmented.step(x, u))

def test_user_plant_loads_from_import_path():
    plant = load_plant("examples.pendulum_cart:make_plant")
    assert isinstance(plant, Plant) and plant.name == "cart_pendulum"
    assert plant.step(np.zeros((3, plant.nx)), np.zeros((3, plant.nu))).shape == (3, plant.nx)


@pytest.mark.parametrize("ref, message", [
    ("nope", "unknown plant"), ("no_such_module_xyz:make", "cannot import"),
    ("ampc.plants:nothing_here", "no attribute"), ("ampc.plants:BUILTIN", "not an ampc.plants.Plant"),
])
def test_bad_plant_references(ref, message):
    with pytest.raises(PlantError, match=message):
        load_plant(ref)


def test_plant_validates_its_data():
    with pytest.raises(PlantError, match="state_box"):
        Plant(name="bad", state_names=("a",), state_units=("m",), control_names=("u",), control_units=("1",),
              state_box=[[1.0, -1.0]], control_bounds=[[-1.0, 1.0]], dt=0.1, dynamics=lambda x, u, p: u)
