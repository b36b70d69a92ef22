"""evaluate(..., safety=...): the monitored policy's numbers beside the plain policy's, and the report."""

import json

import numpy as np
import pytest

from ampc.errors import AmpcError
from ampc.evaluate import MPC, EvaluationConfig, evaluate, metrics_tables
from ampc.safety import SafetyConfig
from ampc.teacher import MPCConfig, MPCTeacher

# diverged_scale 2: the zeros policy's far states are slow to label and not needed here.
SMALL = EvaluationConfig(episodes_inside=3, episodes_outside=2, steps=100, workers=1, timing_samples=3,
                         diverged_scale=2.0)


def zeros(x):
    return np.zeros((len(x), 2))


# one worker runs this module (pytest -n N --dist loadgroup): its module fixture is two evaluations
pytestmark = pytest.mark.xdist_group("evaluate-fallback")


@pytest.fixture(scope="module")
def evaluations(bicycle, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    plain = evaluate(zeros, MPCTeacher.shared(bicycle, MPCConfig()), SMALL, cache_dir=cache)
    safe = evaluate(zeros, MPCTeacher.shared(bicycle, MPCConfig()), SMALL, cache_dir=cache, safety=SafetyConfig())
    return plain, safe


def test_plain_numbers_unchanged_and_fallback_reported(evaluations):
    plain, safe = evaluations
    json.dumps(safe.metrics, allow_nan=False)
    assert safe["policy"] == plain["policy"] and safe["mpc"] == plain["mpc"]
    assert "policy_with_fallback" not in plain and "safety" not in plain
    assert safe["safety"] == SafetyConfig().to_dict()
    for region, episodes in (("inside", 3), ("outside", 2)):
        fb, pol = safe["policy_with_fallback"][region], safe["policy"][region]
        assert pol["success_rate"] == 0.0  # zeros alone never reach the target
        assert fb["success_rate"] == fb["mpc_success_rate"] == 1.0  # with the MPC as fallback they do
        assert 0.03 < fb["fallback_rate"] < 1.0
        assert fb["episodes_with_fallback"] == episodes and fb["episodes"] == episodes
        assert set(fb["fallback_reasons"]) == {"region", "next_state", "progress"}
        assert fb["fallback_reasons"]["progress"] > 0
        assert fb["cost_ratio"]["median"] > 0 and fb["state_rmse"]["y"] > 0  # not the MPC's own loop
    # Every outside start lies outside the validated region (B): the MPC takes the first step.
    out = safe.rollouts["outside"]
    np.testing.assert_allclose(out["policy_with_fallback"].controls[:, 0], out["mpc"].controls[:, 0])
    assert safe["policy_with_fallback"]["outside"]["fallback_reasons"]["region"] >= 1 / SMALL.steps
    assert set(safe["time_per_step_s"]["policy_with_fallback"]) == {"median", "p95"}
    assert safe.episode("inside", "policy_with_fallback").shape == (SMALL.steps + 1, 4)


def test_report_shows_fallback(evaluations):
    plain, safe = evaluations
    captions = [t[0] for t in metrics_tables(safe.metrics)]
    assert any("fallback" in c for c in captions)
    assert not any("fallback" in c for c in (t[0] for t in metrics_tables(plain.metrics)))
    table = next(t for t in metrics_tables(safe.metrics) if "fallback" in t[0])
    header, rows = table[1], table[2]
    assert [r[0] for r in rows] == ["inside", "outside"]
    row = dict(zip(header, rows[0]))
    assert row["with fallback"] == 1.0 and row["fallback rate (steps)"] == \
        safe["policy_with_fallback"]["inside"]["fallback_rate"]


def test_mpc_needs_no_fallback(bicycle):
    with pytest.raises(AmpcError, match="needs none"):
        evaluate(MPC, MPCTeacher.shared(bicycle, MPCConfig()), SMALL, safety=SafetyConfig())


def test_cli_evaluate_fallback(tmp_path, bicycle):
    from ampc.policy import Policy, save_policy
    from tests.inprocess import run_ampc

    save_policy(Policy.from_plant(bicycle, hidden=(16, 16), seed=3), tmp_path / "pol")  # untrained
    rc, stdout, stderr = run_ampc("evaluate", "--policy", tmp_path / "pol", "--out", tmp_path / "ev",  # in this process
                                  "--episodes-inside", "2", "--episodes-outside", "0", "--steps", "60", "--workers", "1",
                                  "--fallback")
    assert rc == 0, stderr
    assert "with MPC fallback" in stdout
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    fb = m["policy_with_fallback"]["inside"]
    assert fb["episodes"] == 2 and fb["fallback_rate"] > 0.05
    assert fb["success_rate"] >= m["policy"]["inside"]["success_rate"]
    assert "MPC as fallback" in (tmp_path / "ev" / "report.html").read_text()
