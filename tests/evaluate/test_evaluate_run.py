"""evaluate() end to end on tiny sizes: the MPC as policy, a zeros policy, the LQR baseline."""

import json

import numpy as np
import pytest

from ampc.evaluate import MPC, EvaluationConfig, clipped_lqr_act, evaluate, mpc_reference
from ampc.parallel import make_executor
from ampc.plants import make_bicycle
from ampc.teacher import MPCConfig, MPCTeacher

SMALL = EvaluationConfig(episodes_inside=3, episodes_outside=2, steps=60, workers=1, timing_samples=4)

# one worker runs this module (pytest -n N --dist loadgroup): its module fixtures are evaluations
pytestmark = pytest.mark.xdist_group("evaluate-run")


@pytest.fixture(scope="module")
def plant():
    return make_bicycle()


@pytest.fixture(scope="module")
def mpc_eval(plant, tmp_path_factory):
    return evaluate(MPC, MPCTeacher.shared(plant, MPCConfig()), SMALL, cache_dir=tmp_path_factory.mktemp("cache"))


def test_metrics_structure_is_spec_section_5(mpc_eval, plant):
    m = mpc_eval.metrics
    json.dumps(m, allow_nan=False)
    assert m["plant"] == "bicycle"
    assert m["evaluation"]["episodes"] == {"inside": 3, "outside": 2}
    assert m["evaluation"]["steps"] == 60 and m["evaluation"]["seed"] == 0
    for region in ("inside", "outside"):
        assert 0.0 <= m["mpc"][region]["success_rate"] <= 1.0
        pol = m["policy"][region]
        for key in ("rmse_policy_states", "rmse_expert_states", "success_rate", "state_rmse", "cost_ratio"):
            assert key in pol
        assert set(pol["state_rmse"]) == set(plant.state_names)
        assert set(pol["cost_ratio"]) >= {"median", "p95"}
    t = m["time_per_step_s"]
    assert set(t["mpc"]) >= {"median", "p95"} and set(t["policy"]) >= {"median", "p95"}
    assert "speedup_median" in t


def test_mpc_as_policy_is_exact(mpc_eval):
    for region in ("inside", "outside"):
        pol, mpc = mpc_eval["policy"][region], mpc_eval["mpc"][region]
        assert pol["rmse_expert_states"] == 0.0
        assert pol["rmse_policy_states"] == 0.0
        assert all(v == 0.0 for v in pol["state_rmse"].values())
        assert pol["cost_ratio"]["median"] == 1.0
        assert pol["success_rate"] == mpc["success_rate"] == pol["mpc_success_rate"]
    assert mpc_eval["mpc"]["inside"]["success_rate"] == 1.0  # 60 steps suffice from inside
    assert mpc_eval["time_per_step_s"]["speedup_median"] == 1.0
    assert mpc_eval.episode("inside", "mpc").shape == (61, 4)
    assert mpc_eval.rollouts["outside"]["policy"].states.shape == (2, 61, 4)


def test_zeros_policy_fails(plant, tmp_path):
    cfg = EvaluationConfig(episodes_inside=4, episodes_outside=0, steps=60, workers=1, timing_samples=3,
                           diverged_scale=2.0)  # far states are slow to label and not needed here
    ev = evaluate(lambda x: np.zeros((len(x), 2)), MPCTeacher.shared(plant, MPCConfig()), cfg, cache_dir=tmp_path)
    pol = ev["policy"]["inside"]
    assert pol["success_rate"] < 0.5 and ev["mpc"]["inside"]["success_rate"] == 1.0
    assert pol["rmse_policy_states"] > 1.0 and pol["rmse_expert_states"] > 0.1
    assert pol["cost_ratio"]["median"] > 1.0
    assert pol["states_excluded_diverged"] > 0
    assert pol["states_visited"] == 4 * 60
    assert "outside" not in ev["policy"] and ev["evaluation"]["episodes"]["outside"] == 0


def test_clipped_lqr_baseline(plant, tmp_path):
    teacher = (MPCTeacher.shared(plant, MPCConfig()))
    act = clipped_lqr_act(teacher)
    x = np.array([[0.1, 0.0, 0.0, 0.0], [100.0, 0.0, 0.0, 0.0]])
    assert np.allclose(act(x)[0], -teacher.K @ x[0])
    assert np.all(np.abs(act(x)[1]) <= 10.0)
    cfg = EvaluationConfig(episodes_inside=2, episodes_outside=0, steps=40, workers=1, timing_samples=3)
    ev = evaluate(act, MPCTeacher.shared(plant, MPCConfig()), cfg, cache_dir=tmp_path)
    pol = ev["policy"]["inside"]
    assert 0.0 < pol["rmse_expert_states"] < 10 and 0.0 < pol["rmse_policy_states"] < 10
    assert ev["time_per_step_s"]["policy"]["median"] < ev["time_per_step_s"]["mpc"]["median"]


def test_parallel_reference_equals_serial(plant):
    x0 = np.array([[0.5, -0.3, 0.2, 0.1], [1.0, 1.0, -0.5, 0.3], [-1.5, 0.2, 0.8, -0.4]])
    serial = mpc_reference(MPCTeacher.shared(plant, MPCConfig()), x0, 15, make_executor(1), cache=False)
    ex = make_executor(2)
    try:
        par = mpc_reference(MPCTeacher.shared(plant, MPCConfig()), x0, 15, ex, cache=False)
    finally:
        ex.close()
    assert np.array_equal(serial.states, par.states) and np.array_equal(serial.controls, par.controls)
    assert np.array_equal(serial.labels.controls, par.labels.controls)
    assert par.labels.controls.shape == (3 * 15, 2)
    # labels are episode-major: row i * T + t is the control applied at step t of episode i
    assert np.array_equal(par.labels.controls.reshape(3, 15, 2), par.controls)


def test_unknown_policy_string(plant):
    from ampc.errors import AmpcError

    with pytest.raises(AmpcError):
        evaluate("lqr", MPCTeacher.shared(plant, MPCConfig()), SMALL)
