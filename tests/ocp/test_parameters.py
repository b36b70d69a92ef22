"""Parameters of the OCP that are plant parameters or setpoints (issue 11, item 1)."""

import casadi as ca
import numpy as np
import pytest

from ampc.ocp import OCP, OCPError, Parameter
from ampc.plants.bicycle import make_bicycle
from ampc.sim import rollout, teacher_rollout
from ampc.teacher import MPCConfig, MPCTeacher

# the zero-control guess: the same start for both (the LQR guess of a parametric OCP is the nominal plant's)
CONFIG = MPCConfig(solver="ipopt", guesses=("zero",))
V_R = (Parameter("v_r", 0.5, 1.5, "m/s"),)


@pytest.fixture(scope="module")
def parametric():
    return OCP(make_bicycle(), horizon=10, parameters=V_R)


@pytest.fixture(scope="module")
def teacher(parametric):
    return MPCTeacher(parametric, CONFIG)


def _states(plant, n, seed):
    rng = np.random.default_rng(seed)
    return plant.state_low + rng.uniform(size=(n, plant.nx)) * (plant.state_high - plant.state_low)


@pytest.mark.parametrize("v_r", [0.6, 1.4])
def test_v_r_as_a_parameter_labels_as_the_plant_with_that_v_r(teacher, parametric, v_r):
    fixed_plant = make_bicycle(v_r=v_r)
    # the parametric OCP has one terminal weight (the nominal plant's): the fixed one is given it
    fixed = MPCTeacher(OCP(fixed_plant, horizon=10, P=parametric.P), CONFIG)
    x = _states(fixed_plant, 12, seed=int(v_r * 10))
    got = teacher.label(x, np.full((len(x), 1), v_r))
    want = fixed.label(x)
    assert (got.status == "ok").all() and (want.status == "ok").all()
    np.testing.assert_allclose(got.controls, want.controls, atol=1e-8, rtol=0)
    # and the model really depends on p: the nominal value gives other labels
    nominal = teacher.label(x, np.full((len(x), 1), 1.0))
    assert np.abs(nominal.controls - got.controls).max() > 1e-3


def test_parametric_step_advances_each_row_with_its_own_value(bicycle):
    x = _states(bicycle, 6, seed=1)
    u = np.random.default_rng(2).uniform(-1, 1, size=(6, 2))
    v = np.linspace(0.5, 1.5, 6)
    got = bicycle.parametric_step(x, u, v[:, None], ["v_r"])
    for i in range(6):
        np.testing.assert_allclose(got[i], make_bicycle(v_r=v[i]).step(x[i:i + 1], u[i:i + 1])[0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(bicycle.parametric_step(x, u, np.empty((6, 0)), []), bicycle.step(x, u))
    # the OCP's step takes its parameters in its order (and leaves what is not a plant parameter)
    ocp = OCP(bicycle, parameters=(Parameter("y_ref", -1, 1),) + V_R, target=lambda p: ca.vertcat(p[0], 0, 0, 0))
    p = np.column_stack([np.zeros(6), v])
    np.testing.assert_array_equal(ocp.step(x, u, p), got)
    np.testing.assert_array_equal(ocp.step(x, u), bicycle.step(x, u))


def test_the_closed_loop_simulates_each_episode_with_its_parameters(teacher, bicycle):
    x0 = _states(bicycle, 2, seed=3) * 0.5
    p = np.array([[0.6], [1.4]])
    run = teacher_rollout(teacher, x0, 5, params=p)
    for i, v in enumerate(p[:, 0]):
        plant = make_bicycle(v_r=v)
        # the applied controls of the episode drive the plant with that episode's v_r
        xs = [x0[i]]
        for t in range(5):
            xs.append(plant.step(xs[-1][None], run.controls[i, t][None])[0])
        np.testing.assert_allclose(run.states[i], np.array(xs), atol=1e-12)
        # and each control is the label at that state with that parameter
        lab = teacher.label(run.states[i, :-1], np.full((5, 1), v))
        np.testing.assert_allclose(run.controls[i], lab.controls, atol=1e-9)
    # a controller of the states alone is still called with them alone
    plain = rollout(lambda s: np.zeros((len(s), 2)), bicycle, x0, 3)
    assert plain.states.shape == (2, 4, 4)


def test_a_setpoint_moves_the_target_and_the_default_cost(bicycle):
    # y_ref: a commanded lateral offset; the default costs are around (y_ref, 0, 0, 0)
    ocp = OCP(bicycle, horizon=10, parameters=(Parameter("y_ref", -0.5, 0.5, "m"),),
              target=lambda p: ca.vertcat(p[0], 0, 0, 0))
    np.testing.assert_allclose(ocp.target_centre(np.array([[0.3], [-0.2]])),
                               [[0.3, 0, 0, 0], [-0.2, 0, 0, 0]])
    teacher = MPCTeacher(ocp, CONFIG)
    at_ref = np.array([[0.3, 0.0, 0.0, 0.0]])
    # at its setpoint with zero speed error, holding still is optimal; elsewhere it is not
    np.testing.assert_allclose(teacher.label(at_ref, [[0.3]]).controls, 0.0, atol=1e-6)
    assert np.abs(teacher.label(at_ref, [[-0.3]]).controls).max() > 1e-2
    # the default (no target) is today's: the plant's target centre, else the origin
    np.testing.assert_array_equal(OCP(bicycle).target_centre(), np.zeros((1, 4)))


def test_bad_parameters_are_one_line_errors(bicycle):
    with pytest.raises(OCPError) as err:
        OCP(bicycle, parameters=(Parameter("wheel", 0.5, 1.5),))
    msg = str(err.value)
    assert "'wheel'" in msg and "v_r" in msg and "\n" not in msg  # names it and what the plant has
    with pytest.raises(OCPError, match="named like states or controls"):
        OCP(bicycle, parameters=(Parameter("y", 0.5, 1.5),))
    with pytest.raises(OCPError, match=r"range \[1.5, 0.5\] is empty or inverted"):
        Parameter("v_r", 1.5, 0.5)
    with pytest.raises(OCPError, match="target must be a callable"):
        OCP(bicycle, parameters=V_R, target=[0, 0, 0, 0])
    with pytest.raises(OCPError, match="target"):
        OCP(bicycle, parameters=(Parameter("y_ref", -1, 1),), target=lambda p: ca.vertcat(p[0], 0))


def test_an_ocp_without_plant_parameters_predicts_as_before(bicycle):
    assert "dynamics" not in OCP(bicycle).functions
    assert OCP(bicycle, parameters=V_R).plant_parameter_names == ("v_r",)
    # a plant parameter changes the fingerprint (the model) but the plant stays the same
    assert OCP(bicycle, parameters=V_R).fingerprint != OCP(bicycle).fingerprint


def test_a_plant_parameter_with_an_input_rate_term(bicycle):
    from ampc.ocp import InputRate

    ocp = OCP(bicycle, horizon=5, parameters=V_R, input_rate=InputRate(weight=[0.1, 0.1]))
    f = ocp.functions["dynamics"]
    x = np.array([0.1, 0.2, 0.1, 0.05, 0.3, -0.2])
    u = np.array([0.5, -0.5])
    got = np.asarray(f(x, u, [0.7])).ravel()
    want = make_bicycle(v_r=0.7).step(x[None, :4], u[None])[0]
    np.testing.assert_allclose(got, np.concatenate([want, u]), atol=1e-12)
    np.testing.assert_allclose(ocp.label_plant.parametric_step(x[None], u[None], [[0.7]], ["v_r"])[0], got, atol=1e-12)


def test_a_parametric_ocp_takes_the_fast_path_with_the_same_labels():
    # a plant parameter keeps SPEC section 2's form: fatrop's presolve and refine steps run,
    # and the labels are those of the fast teacher on the plant with that v_r
    ocp = OCP(make_bicycle(), horizon=10, parameters=V_R)
    config = MPCConfig(guesses=("zero",))
    fast = MPCTeacher(ocp, config)
    assert ocp.is_standard and fast._presolve and fast._refine
    fixed = MPCTeacher(OCP(make_bicycle(v_r=1.3), horizon=10, P=ocp.P), config)
    x = _states(make_bicycle(), 40, seed=5)
    got = [fast.solve(s, [1.3]) for s in x]
    want = fixed.label(x)
    assert {s.stage for s in got} >= {"unbounded", "refine"}
    np.testing.assert_allclose([s.control for s in got], want.controls, atol=1e-9, rtol=0)
    # and they are IPOPT's labels of the parametric OCP (the general solver on the same NLP)
    ipopt = MPCTeacher(ocp, CONFIG).label(x, np.full((len(x), 1), 1.3))
    close = np.abs(ipopt.controls - want.controls).max(axis=1) < 1e-5
    assert close.mean() >= 0.9
