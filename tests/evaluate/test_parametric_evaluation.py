"""Evaluation with parameters (issue 11, item 3): seeded p per episode, outside-range p, setpoint
schedules, success around the moved target, the reference cache keyed by p, per-bin metrics."""

import json

import casadi as ca
import numpy as np
import pytest

from ampc.evaluate import MPC, EvaluationConfig, clipped_lqr_act, evaluate, reference_key
from ampc.evaluate import parameters as par
from ampc.evaluate.report import metrics_tables
from ampc.evaluate.validation import validate
from ampc.ocp import OCP, Parameter
from ampc.plants.bicycle import make_bicycle
from ampc.plants.double_integrator import make_double_integrator
from ampc.sim import rollout
from ampc.teacher import MPCConfig, MPCTeacher

pytestmark = pytest.mark.xdist_group("evaluate-parameters")

X_REF = Parameter("x_ref", -0.5, 0.5, "m")
SMALL = EvaluationConfig(episodes_inside=6, episodes_outside=2, episodes_outside_parameters=3, steps=40, workers=1,
                         timing_samples=3, holdable_horizon=0)


@pytest.fixture(scope="module")
def plant():
    return make_double_integrator()


@pytest.fixture(scope="module")
def teacher(plant):
    """An MPC that moves the first position to the setpoint x_ref."""
    ocp = OCP(plant, horizon=10, parameters=(X_REF,), target=lambda p: ca.vertcat(p[0], 0, 0, 0))
    return MPCTeacher(ocp, MPCConfig())


@pytest.fixture(scope="module")
def recorded(teacher, tmp_path_factory):
    """The MPC's evaluation and the LQR law to the origin, evaluated as a parametric policy that
    records the parameters it is given."""
    seen = []
    lqr = clipped_lqr_act(teacher)

    def act(states, params):
        seen.append(np.array(params))
        return lqr(states)

    cache = tmp_path_factory.mktemp("cache")
    ev = evaluate(act, teacher, SMALL, cache_dir=cache, policy_parameters=True)
    return ev, seen, cache


def test_parameters_are_seeded_in_range_and_beyond_it(teacher):
    regions = {"inside": 50, "outside": 20, par.OUTSIDE_PARAMETERS: 200}
    a = par.evaluation_parameters((X_REF,), regions, SMALL)
    b = par.evaluation_parameters((X_REF,), regions, SMALL)
    other = par.evaluation_parameters((X_REF,), regions, EvaluationConfig(seed=1))
    for r in regions:
        np.testing.assert_array_equal(a[r], b[r])
        assert a[r].shape == (regions[r], 1)
        assert not np.array_equal(a[r], other[r])
    for r in ("inside", "outside"):
        assert np.all((a[r] >= X_REF.low) & (a[r] <= X_REF.high))
    beyond = a[par.OUTSIDE_PARAMETERS][:, 0]
    width = X_REF.high - X_REF.low
    assert np.all((beyond < X_REF.low) | (beyond > X_REF.high))
    assert np.all((beyond >= X_REF.low - 0.1 * width) & (beyond <= X_REF.high + 0.1 * width))
    assert (beyond < X_REF.low).any() and (beyond > X_REF.high).any()  # both ends
    # a region's p does not depend on another region's size
    fewer = par.evaluation_parameters((X_REF,), {"inside": 10, "outside": 3}, SMALL)
    np.testing.assert_array_equal(fewer["inside"], a["inside"][:10])


def test_policy_and_mpc_see_each_episodes_p(recorded, teacher):
    ev, seen, _ = recorded
    assert set(ev.rollouts) == {"inside", "outside", par.OUTSIDE_PARAMETERS}
    expected = par.evaluation_parameters((X_REF,), {r: len(x) for r, x in ev.states.items()}, SMALL)
    for r in ev.rollouts:
        np.testing.assert_array_equal(ev.params[r], expected[r])
    # the policy's closed loop: one call per step with each episode's p
    steps = SMALL.steps
    np.testing.assert_array_equal(seen[0], ev.params["inside"])
    assert all(np.array_equal(s, ev.params["inside"]) for s in seen[:steps])
    # the MPC drove each inside episode to its own setpoint
    final = ev.rollouts["inside"]["mpc"].states[:, -1, 0]
    np.testing.assert_allclose(final, ev.params["inside"][:, 0], atol=0.1)
    m = ev.metrics
    json.dumps(m, allow_nan=False)
    assert m["evaluation"]["parameters"]["names"] == ["x_ref"]
    assert m["evaluation"]["parameters"]["outside_parameters_episodes"] == 3


def test_success_is_around_the_moved_target(recorded, plant):
    ev, _, _ = recorded
    m = ev.metrics
    half = m["evaluation"]["target_set"][0]
    p = ev.params["inside"][:, 0]
    # the LQR law regulates to the origin: it succeeds only where the setpoint is within the target set of 0
    assert m["mpc"]["inside"]["success_rate"] == 1.0
    expected = np.mean(np.abs(p) <= half)
    assert expected < 1.0  # some setpoint moved beyond the target set (the test's premise)
    assert m["policy"]["inside"]["success_rate"] <= expected
    assert m["policy"]["inside"]["success_rate"] < m["mpc"]["inside"]["success_rate"]


def test_by_parameter_bins_sum_to_the_totals(recorded):
    ev, _, _ = recorded
    for region, pol in ev.metrics["policy"].items():
        entry = pol["by_parameter"]["x_ref"]
        bins = entry["bins"]
        assert sum(b["episodes"] for b in bins) == pol["episodes"]
        assert sum(b["successes"] for b in bins) == round(pol["success_rate"] * pol["episodes"])
        assert sum(b["mpc_successes"] for b in bins) == round(ev.metrics["mpc"][region]["success_rate"]
                                                              * pol["episodes"])
        labelled = sum(b["labelled_states"] for b in bins)
        assert labelled == pol["states_visited"] - pol["states_excluded_diverged"] - pol["mpc_label_failures"] \
            - pol["states_non_finite_control"]
        sq = sum(b["labelled_states"] * b["rmse_policy_states"] ** 2 for b in bins if b["labelled_states"])
        assert np.sqrt(sq / labelled) == pytest.approx(pol["rmse_policy_states"], rel=1e-9)
    names = [b["bin"] for b in ev.metrics["policy"][par.OUTSIDE_PARAMETERS]["by_parameter"]["x_ref"]["bins"]]
    assert "below" in names or "above" in names
    assert set(names) - {"below", "above"} == {0, 1, 2}  # the thirds are always listed
    tables = [t for t in metrics_tables(ev.metrics) if t[0].startswith("Results per parameter bin")]
    assert len(tables) == 1 and len(tables[0][2]) >= 3


def test_reference_cache_key_includes_p(teacher, recorded):
    ev, _, cache = recorded
    x0, p = ev.states["inside"], ev.params["inside"]
    key = reference_key(teacher, x0, SMALL.steps, None, p)
    assert key != reference_key(teacher, x0, SMALL.steps, None, p + 0.01)
    assert key != reference_key(teacher, x0, SMALL.steps)
    assert any(key[:40] in f.name for f in cache.iterdir())


def test_setpoint_schedule_changes_at_multiples_of_k(teacher, plant):
    cfg = EvaluationConfig(episodes_inside=4, episodes_outside=1, episodes_outside_parameters=2, steps=30, workers=1,
                           timing_samples=2, holdable_horizon=0, setpoint_every=7)
    p = par.evaluation_parameters((X_REF,), {"inside": 4, par.OUTSIDE_PARAMETERS: 2}, cfg,
                                  par.target_parameters(teacher.ocp))
    assert par.target_parameters(teacher.ocp) == (0,)
    inside = p["inside"]
    assert inside.shape == (4, 30, 1)
    changes = np.flatnonzero(np.any(np.diff(inside[..., 0], axis=1) != 0, axis=0)) + 1
    assert set(changes) == {7, 14, 21, 28}
    assert np.all((inside >= X_REF.low) & (inside <= X_REF.high))
    beyond = p[par.OUTSIDE_PARAMETERS]
    assert np.all((beyond < X_REF.low) | (beyond > X_REF.high))
    # the rollout takes the per-step form: the controller sees step t's row
    seen = []
    rollout(lambda x, q: seen.append(q.copy()) or np.zeros((len(x), plant.nu)), plant,
            np.zeros((4, plant.nx)), 30, params=inside, parameter_names=["x_ref"])
    np.testing.assert_array_equal(np.stack(seen, axis=1), inside)
    # the evaluator judges each episode around its final setpoint
    ev = evaluate(MPC, teacher, cfg, reference_cache=False)
    np.testing.assert_array_equal(ev.params["inside"], inside)
    assert ev.metrics["evaluation"]["parameters"]["setpoint_every"] == 7


def test_per_step_plant_parameters_match_per_episode():
    bike = make_bicycle()
    x0 = np.array([[0.1, 0.2, 0.0, 0.0], [-0.2, 0.1, 0.05, 0.0]])
    v = np.array([[0.6], [1.4]])

    def ctrl(x, p):
        return np.full((len(x), bike.nu), 0.1)

    a = rollout(ctrl, bike, x0, 12, params=v, parameter_names=["v_r"])
    b = rollout(ctrl, bike, x0, 12, params=np.repeat(v[:, None], 12, axis=1), parameter_names=["v_r"])
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.allclose(a.states[0], rollout(ctrl, bike, x0, 12, params=v[::-1],
                                                parameter_names=["v_r"]).states[0])


def test_state_only_evaluation_ignores_the_parameter_options(plant, tmp_path):
    teacher = MPCTeacher(OCP(plant, horizon=10), MPCConfig())
    lqr = clipped_lqr_act(teacher)
    base = EvaluationConfig(episodes_inside=3, episodes_outside=2, steps=30, workers=1, timing_samples=0,
                            holdable_horizon=0)
    other = EvaluationConfig(episodes_inside=3, episodes_outside=2, steps=30, workers=1, timing_samples=0,
                             holdable_horizon=0, episodes_outside_parameters=7, setpoint_every=5,
                             parameter_margin=0.3, parameter_bins=5)
    a = evaluate(lqr, teacher, base, cache_dir=tmp_path)
    b = evaluate(lqr, teacher, other, cache_dir=tmp_path)
    assert a.params is None and b.params is None
    assert set(a.rollouts) == {"inside", "outside"}
    drop = lambda m: {k: v for k, v in m.items() if k != "time_per_step_s"}  # noqa: E731
    assert drop(a.metrics) == drop(b.metrics)
    assert "parameters" not in a.metrics["evaluation"]
    assert "by_parameter" not in a.metrics["policy"]["inside"]
    # the reference of a state-only teacher is keyed as before parameters existed
    assert any(reference_key(teacher, a.states["inside"], 30)[:40] in f.name for f in tmp_path.iterdir())


def test_validation_reports_each_third(teacher):
    mpc = validate(MPC, teacher, samples=9, steps=40, holdable_horizon=10)
    zero = validate(lambda x: np.zeros((len(x), 2)), teacher, samples=9, steps=40, holdable_horizon=10)
    np.testing.assert_array_equal(mpc.params, zero.params)  # same seed: the same starts and p
    np.testing.assert_array_equal(mpc.initial_states, zero.initial_states)
    d = mpc.to_dict()
    bins = d["by_parameter"]["x_ref"]["bins"]
    assert len(bins) == 3 and sum(b["samples"] for b in bins) == 9
    assert sum(b["successes"] for b in bins) == d["successes"]
    assert all(b["success_rate_holdable"] in (None, 1.0) for b in bins)
    zb = zero.to_dict()["by_parameter"]["x_ref"]["bins"]
    assert sum(b["successes"] for b in zb) == zero.successes < mpc.successes
