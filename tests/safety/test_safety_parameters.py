"""The MPC-fallback monitor with an OCP's parameters: the policy and the fallback take each row's
p, the region includes the parameter ranges, progress is measured about the moved target, and
validation and evaluation run the monitored loop with parameters."""

import casadi as ca
import numpy as np
import pytest

from ampc.errors import AmpcError
from ampc.evaluate import EvaluationConfig, MPC, clipped_lqr_act, evaluate
from ampc.evaluate.validation import validate
from ampc.ocp import OCP, Parameter
from ampc.plants.double_integrator import make_double_integrator
from ampc.safety import SafetyConfig, SafetyMonitor, monitored_rollout
from ampc.teacher import MPCConfig, MPCTeacher, lqr_gain

X_REF = Parameter("x_ref", -0.5, 0.5, "m")


@pytest.fixture(scope="module")
def teacher():
    """An MPC that moves the first position to the setpoint x_ref."""
    plant = make_double_integrator()
    ocp = OCP(plant, horizon=10, parameters=(X_REF,), target=lambda p: ca.vertcat(p[0], 0, 0, 0))
    return MPCTeacher(ocp, MPCConfig())


def tracking(teacher):
    """The clipped LQR law about the setpoint: a parametric policy that succeeds."""
    k, plant = lqr_gain(teacher), teacher.plant

    def act(x, p):
        r = teacher.ocp.target_centre(p)
        return np.clip(-(np.asarray(x) - r) @ k.T, plant.u_low, plant.u_high)

    return act


def test_checks_take_each_rows_parameters(teacher):
    plant = teacher.plant
    track, to_origin = tracking(teacher), clipped_lqr_act(teacher)
    m = SafetyMonitor(policy=track, teacher=teacher)
    p = np.array([[0.4], [-0.4]])
    x = teacher.ocp.target_centre(p) + 0.05  # near each row's own setpoint
    assert not any(m.check(x, track(x, p), p)[r].any() for r in ("region", "next_state", "progress"))
    # the law to the origin leaves the setpoint: V about r(p) rises, so progress fails there
    assert m.check(x, to_origin(x), p)["progress"].all()
    # a parameter beyond its declared range is outside the validated region
    beyond = np.array([[0.7], [0.0]])
    np.testing.assert_array_equal(m.check(x, track(x, beyond), beyond)["region"], [True, False])
    # the decision calls the policy and the fallback with each row's p
    seen = []

    def label(states, params):
        seen.append(params.copy())
        return teacher.label(states, params)

    d = SafetyMonitor(policy=lambda s, q: to_origin(s), teacher=teacher, label=label).decide(x, p)
    assert d.fallback.all() and len(seen) == 1
    np.testing.assert_array_equal(seen[0], p)
    np.testing.assert_allclose(d.controls, np.clip(teacher.label(x, p).controls, plant.u_low, plant.u_high))


def test_bad_parameters_are_one_line(teacher):
    m = SafetyMonitor(policy=tracking(teacher), teacher=teacher)
    x = np.zeros((2, teacher.plant.nx))
    with pytest.raises(AmpcError, match="declares parameters \\(x_ref\\): give the safety monitor"):
        m.decide(x)
    with pytest.raises(AmpcError, match="params of shape \\(2, 1\\)"):
        m.decide(x, np.zeros((3, 1)))


def test_monitored_loop_with_parameters_reaches_the_setpoints(teacher):
    """A policy that ignores the setpoint (the law to the origin) fails from most starts; the
    monitor hands those steps to the MPC, and the loop reaches each episode's setpoint."""
    to_origin = clipped_lqr_act(teacher)
    steps, n = 60, 8
    common = dict(samples=n, steps=steps, seed=0, holdable_horizon=0, controller_parameters=True)
    ignore = lambda x, p: to_origin(x)  # noqa: E731
    alone = validate(ignore, teacher, **common)
    mpc = validate(MPC, teacher, samples=n, steps=steps, seed=0, holdable_horizon=0)
    safe = validate(ignore, teacher, safety=SafetyConfig(lookahead=5), **common)
    assert alone.success.mean() < mpc.success.mean()
    assert safe.success.mean() >= mpc.success.mean() and safe.fallback["fallback_rate"] > 0
    # the same loop, by hand, with a per-episode p
    x0 = np.zeros((2, teacher.plant.nx))
    p = np.array([[0.3], [-0.3]])
    run = monitored_rollout(SafetyMonitor(policy=ignore, teacher=teacher), x0, steps, params=p)
    np.testing.assert_allclose(run.rollout.states[:, -1, 0], p[:, 0], atol=0.05)


def test_evaluation_with_fallback_and_parameters(teacher, tmp_path):
    cfg = EvaluationConfig(episodes_inside=4, episodes_outside=0, episodes_outside_parameters=0, steps=40,
                           workers=1, timing_samples=2, holdable_horizon=0)
    to_origin = clipped_lqr_act(teacher)
    ev = evaluate(to_origin, teacher, cfg, cache_dir=tmp_path, safety=SafetyConfig())
    fb = ev["policy_with_fallback"]["inside"]
    assert fb["success_rate"] >= ev["policy"]["inside"]["success_rate"] and fb["fallback_rate"] > 0
