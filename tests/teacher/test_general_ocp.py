"""The MPC teacher on OCPs beyond SPEC section 2's form: full weights, path constraints (hard and
soft), the state box hard or absent, a terminal set, an input-rate term and parameters."""

import pickle
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from ampc.ocp import OCP, InputRate, Parameter, PathConstraint, TerminalSet
from ampc.teacher import MPCConfig, MPCTeacher, TeacherError

HORIZON = 10
#: a round keep-out region in (y, theta) on the way of bicycle starts with y > 1
CENTRE, RADIUS = (0.8, -0.3), 0.3
#: bicycle starts: the first four head through the keep-out region without the constraint
STATES = np.array([[1.4, -0.42, -0.04, -0.71], [1.86, 0.83, -0.57, 0.09], [1.28, -0.98, -0.04, -0.31],
                   [1.73, -1.02, -0.71, -0.44], [1.57, 0.34, -0.06, 0.55], [0.3, 0.0, 0.2, 0.0]])
FULL_Q = np.array([[0.25, 0, 0.2, 0], [0, 0.25, 0, 0], [0.2, 0, 1, 0], [0, 0, 0, 1]])


def keep_out(x, u, p):
    """``r^2 - (y - yc)^2 - (theta - tc)^2 <= 0``: outside the disc."""
    return RADIUS ** 2 - (x[0] - CENTRE[0]) ** 2 - (x[2] - CENTRE[1]) ** 2


def inside_disc(states):
    return RADIUS ** 2 - (states[:, 0] - CENTRE[0]) ** 2 - (states[:, 2] - CENTRE[1]) ** 2


def teacher(ocp, solver="fatrop", **kwargs):
    return MPCTeacher(ocp, MPCConfig(solver=solver, jit=False, **kwargs))


@pytest.fixture(scope="module")
def unconstrained(bicycle):
    return teacher(OCP(bicycle, horizon=HORIZON, Q=FULL_Q))


@pytest.mark.parametrize("soft", [False, True], ids=["hard", "soft"])
def test_full_q_and_a_keep_out_region_hold_at_the_labels_for_fatrop_and_ipopt(bicycle, unconstrained, soft):
    ocp = OCP(bicycle, horizon=HORIZON, Q=FULL_Q, constraints=(PathConstraint(keep_out, name="disc", soft=soft),))
    fast, ref = teacher(ocp), teacher(ocp, "ipopt", fallback=None)
    assert fast.ocp is ocp and not ocp.is_standard
    free = [unconstrained.solve(x) for x in STATES]
    entered = [inside_disc(s.states[1:]).max() > 0.03 for s in free]
    assert entered[:4] == [True] * 4  # without the constraint these paths cross the region
    for i, x in enumerate(STATES):
        f, r = fast.solve(x), ref.solve(x)
        assert f.success and r.success and f.solver == "fatrop"
        for sol in (f, r):  # the constraint holds on the predicted states x_1..x_N
            assert inside_disc(sol.states[1:]).max() <= 1e-6
            np.testing.assert_allclose(sol.states[0], x, atol=1e-9)
            np.testing.assert_allclose(sol.states[1:], bicycle.step(sol.states[:-1], sol.controls), atol=1e-7)
        np.testing.assert_allclose(f.control, r.control, atol=1e-6)  # the same local minimum
        if entered[i]:
            assert np.abs(f.control - free[i].control).max() > 0.1  # the region moved the label
            assert inside_disc(f.states[1:]).max() > -1e-6  # ... and is active
        else:
            np.testing.assert_allclose(f.control, free[i].control, atol=1e-6)
    labels = fast.label(STATES)
    np.testing.assert_allclose(labels.controls, [fast.solve(x).control for x in STATES], atol=0)


def test_a_soft_constraint_with_a_small_penalty_is_violated(bicycle):
    weak = PathConstraint(keep_out, soft=True, slack_quadratic=1.0, slack_linear=0.0)
    sol = teacher(OCP(bicycle, horizon=HORIZON, Q=FULL_Q, constraints=(weak,))).solve(STATES[0])
    assert sol.success and inside_disc(sol.states[1:]).max() > 1e-3


def test_constraint_rows_on_the_state_skip_x0_and_rows_on_the_control_hold_at_every_stage(bicycle):
    start = np.array([0.52, 0.0, -0.3, 0.0])  # x_0 in the disc, leaving it: a hard "path" constraint is feasible
    both = PathConstraint(lambda x, u, p: ca.vertcat(keep_out(x, u, p), u[1] - 1.0))
    sol = teacher(OCP(bicycle, horizon=HORIZON, constraints=(both,))).solve(start)
    assert sol.success
    assert inside_disc(sol.states[:1]).max() > 0 and inside_disc(sol.states[1:]).max() <= 1e-6
    assert sol.controls[:, 1].max() <= 1.0 + 1e-6 and sol.controls[0, 1] == pytest.approx(1.0, abs=1e-6)
    with_x0 = teacher(OCP(bicycle, horizon=HORIZON, constraints=(PathConstraint(keep_out, stages="all"),)))
    assert not with_x0.solve(start).success  # x_0 itself violates it


def test_hard_box_and_terminal_set(bicycle):
    x = np.array([1.5, 1.5, 0.6, 0.5])  # a weakly penalised soft box lets gamma leave it
    soft = teacher(OCP(bicycle, horizon=HORIZON, slack_quadratic=1.0, slack_linear=0.0)).solve(x)
    assert soft.success and np.abs(soft.states[1:, 3]).max() > 1.1
    for solver in ("fatrop", "ipopt"):
        sol = teacher(OCP(bicycle, horizon=HORIZON, state_bounds="hard"), solver).solve(x)
        assert sol.success and bicycle.in_box(sol.states[1:] / (1 + 1e-7)).all()
        assert np.abs(sol.states[1:, 3]).max() == pytest.approx(1.0, abs=1e-6)  # held at its bound
    free = teacher(OCP(bicycle, horizon=HORIZON, state_bounds="none")).solve(x)
    assert free.success and np.abs(free.states[1:, 3]).max() > np.abs(soft.states[1:, 3]).max() + 0.02
    ocp = OCP(bicycle, horizon=HORIZON, terminal_set=TerminalSet(level=0.05))
    for solver in ("fatrop", "ipopt"):
        end = teacher(ocp, solver).solve([0.5, 0.2, 0.1, 0.0])
        assert end.success and end.states[-1] @ ocp.P @ end.states[-1] <= 0.05 + 1e-6
    box = OCP(bicycle, horizon=HORIZON, terminal_set=TerminalSet(kind="box", low=[-0.1] * 4, high=[0.1] * 4))
    end = teacher(box).solve([0.5, 0.2, 0.1, 0.0])
    assert end.success and np.abs(end.states[-1]).max() <= 0.1 + 1e-6


def test_input_rate_bound_and_the_previous_control_as_an_input(bicycle):
    ocp = OCP(bicycle, horizon=HORIZON, input_rate=InputRate(weight=[0.1, 0.1], bound=[1.0, 2.0]))
    t = teacher(ocp)
    assert t.plant is ocp.label_plant and t.plant.state_names[-2:] == ("u1_prev", "u2_prev")
    assert t.plant.nx == 6 and t.K.shape == (2, 6) and not t.K[:, 4:].any()
    states = np.array([[1.5, 0, 0, 0, 0, 5.0], [1.2, 0.3, -0.2, 0.1, -3.0, 0.0], [0.3, 0, 0.2, 0, 0, 0]])
    labels = t.label(states)
    ref = teacher(ocp, "ipopt", fallback=None).label(states)
    assert labels.success.all() and ref.success.all()
    np.testing.assert_allclose(labels.controls, ref.controls, atol=1e-6)
    for x in states:
        sol = t.solve(x)
        du = np.diff(np.vstack([x[4:], sol.controls]), axis=0)
        assert np.all(np.abs(du) <= np.array([1.0, 2.0]) * (1 + 1e-7))
        np.testing.assert_allclose(sol.states[1:, 4:], sol.controls, atol=1e-9)  # u_prev carries u
    assert abs(labels.controls[0, 1] - 5.0) == pytest.approx(2.0, abs=1e-6)  # the bound is active
    # without the rate term the first label jumps further than the bound allows
    plain = teacher(OCP(bicycle, horizon=HORIZON)).label(states[:, :4])
    assert np.abs(plain.controls[0] - states[0, 4:]).max() > 2.5
    with pytest.raises(TeacherError, match=r"shape \(n, 6\)"):
        t.label(states[:, :4])


def test_a_weight_only_rate_term_smooths_the_first_control(bicycle):
    x = np.array([1.5, 0, 0, 0])
    plain = teacher(OCP(bicycle, horizon=HORIZON)).solve(x).control
    smooth = teacher(OCP(bicycle, horizon=HORIZON, input_rate=InputRate(weight=[1.0, 1.0]))).solve(np.r_[x, 0, 0])
    assert smooth.success and np.linalg.norm(smooth.control) < 0.8 * np.linalg.norm(plain)


def _setpoint_cost(x, u, p):
    return 0.25 * (x[0] - p[0]) ** 2 + 0.25 * x[1] ** 2 + x[2] ** 2 + x[3] ** 2 + 0.01 * ca.sumsqr(u)


def _setpoint_terminal(x, p):
    return 10 * ((x[0] - p[0]) ** 2 + ca.sumsqr(x[1:]))


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_a_parameter_in_the_cost_moves_the_label(bicycle, solver):
    ocp = OCP(bicycle, horizon=HORIZON, stage_cost=_setpoint_cost, terminal_cost=_setpoint_terminal,
              parameters=(Parameter("y_ref", -1.0, 1.0, unit="m", nominal=0.0),))
    t = teacher(ocp, solver)
    rest = np.array([[0.5, 0, 0, 0]] * 3)
    labels = t.label(rest, np.array([[0.5], [0.0], [1.0]]))
    assert labels.success.all()
    np.testing.assert_allclose(labels.controls[0], 0, atol=1e-6)  # at its setpoint: stay
    default = t.label(rest[:1])  # the nominal y_ref = 0: steer down
    np.testing.assert_allclose(default.controls, labels.controls[1:2], atol=1e-9)
    down, up = t.solve(rest[0], [0.0]), t.solve(rest[0], [1.0])
    assert down.states[-1, 0] < 0.45 and up.states[-1, 0] > 0.55
    assert labels.controls[1, 1] * labels.controls[2, 1] < 0  # opposite steering
    with pytest.raises(TeacherError, match=r"params must have shape \(3, 1\)"):
        t.label(rest, np.zeros((3, 2)))
    with pytest.raises(TeacherError, match="declares no parameters"):
        teacher(OCP(bicycle, horizon=HORIZON)).label(rest, np.zeros((3, 1)))


def test_what_is_optimised_is_the_ocps_and_how_it_is_solved_the_configs(bicycle):
    import dataclasses

    from ampc.ocp.config import OCPConfig

    assert not {"horizon", "q", "r", "slack_quadratic", "slack_linear"} & {f.name for f in dataclasses.fields(MPCConfig)}
    with pytest.raises(TypeError):
        MPCConfig(horizon=10)
    # the [ocp] table's defaults are the OCP's own
    assert OCPConfig().build(bicycle).fingerprint == OCP(bicycle).fingerprint
    built = OCPConfig(horizon=10, q=(0.25, 0.25, 1, 1), slack_linear=5.0).build(bicycle)
    assert built.horizon == 10 and built.slack_linear == 5.0 and np.allclose(np.diag(built.Q), [0.25, 0.25, 1, 1])
    from_plant = MPCTeacher(bicycle, MPCConfig(jit=False))  # a plant: its default OCP
    assert from_plant.ocp.fingerprint == OCP(bicycle).fingerprint and from_plant.ocp.is_standard
    with pytest.raises(TeacherError, match="needs an ampc.ocp.OCP or an ampc.plants.Plant"):
        MPCTeacher("bicycle")


def test_a_custom_cost_of_x_and_u_keeps_the_fast_path(bicycle):
    """A non-quadratic cost of (x, u) is still SPEC section 2's form: presolve and refine apply."""
    def cost(x, u, p):
        return 0.25 * x[0] ** 2 + 0.25 * x[1] ** 2 + x[2] ** 2 + x[3] ** 2 + 0.01 * ca.sumsqr(u) + 0.1 * x[0] ** 4

    ocp = OCP(bicycle, horizon=HORIZON, stage_cost=cost)
    assert ocp.is_standard
    fast, ref = teacher(ocp), teacher(ocp, "ipopt", fallback=None)
    states = np.array([[0.5, -0.5, 0.2, 0.1], [1.9, 1.5, 0.9, 0.5], [2.5, 0.0, 0.0, 0.0]])
    sols = [fast.solve(x) for x in states]
    assert sols[0].stage in ("unbounded", "presolve") and all(s.success for s in sols)
    np.testing.assert_allclose([s.control for s in sols], ref.label(states).controls, atol=1e-6)


def test_a_general_teacher_crosses_processes_with_lambdas_in_its_ocp(bicycle):
    ocp = OCP(bicycle, horizon=HORIZON, stage_cost=lambda x, u, p: ca.sumsqr(x) + 0.01 * ca.sumsqr(u - p[0]),
              parameters=(Parameter("u_ref", -1, 1),),
              constraints=(PathConstraint(lambda x, u, p: keep_out(x, u, p), soft=True),))
    t = teacher(ocp)
    want = t.label(STATES[:2], np.array([[0.5], [-0.5]]))
    code = ("import pickle, sys, numpy as np; t = pickle.loads(sys.stdin.buffer.read()); "
            f"l = t.label(np.array({STATES[:2].tolist()!r}), np.array([[0.5], [-0.5]])); "
            "print(repr(l.controls.tolist())); print(t.fingerprint())")
    out = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(t), capture_output=True, check=True)
    controls, fingerprint = out.stdout.decode().strip().splitlines()
    np.testing.assert_allclose(eval(controls), want.controls, atol=0)
    assert fingerprint == t.fingerprint()


@pytest.mark.slow
def test_compiled_general_teacher_gives_the_interpreted_labels(bicycle):
    ocp = OCP(bicycle, horizon=HORIZON, Q=FULL_Q, constraints=(PathConstraint(keep_out, soft=True),),
              input_rate=InputRate(bound=[5.0, 5.0]))
    compiled = MPCTeacher(ocp, MPCConfig(jit=True))
    assert compiled.compiled
    states = np.hstack([STATES, np.zeros((len(STATES), 2))])
    np.testing.assert_allclose(compiled.label(states).controls, teacher(ocp).label(states).controls, atol=0)
