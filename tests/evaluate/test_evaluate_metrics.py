"""Unit tests of the metric functions and the evaluation states."""

import json

import numpy as np
import pytest

from ampc.evaluate import (
    EvaluationConfig, closed_loop_cost, control_rmse, diverged, episode_success, evaluation_states,
    json_ready, summary, target_half_widths,
)
from ampc.plants import make_bicycle, make_double_integrator


def test_control_rmse_is_the_reports_formula():
    a = np.array([[1.0, 2.0], [0.0, 0.0], [3.0, -1.0]])
    b = np.array([[0.0, 2.0], [0.0, 1.0], [3.0, 1.0]])
    assert control_rmse(a, b) == pytest.approx(np.sqrt((1 + 1 + 4) / (2 * 3)))
    assert control_rmse(a, a) == 0.0
    assert np.isnan(control_rmse(np.empty((0, 2)), np.empty((0, 2))))


def test_target_set_from_plant_or_default():
    assert target_half_widths(make_bicycle()).tolist() == [0.1, 0.1, 0.05, 0.1]
    assert np.allclose(target_half_widths(make_double_integrator()), 0.1)  # 5% of half-width 2
    assert target_half_widths(make_bicycle(), (1, 1, 1, 1)).tolist() == [1, 1, 1, 1]


def _traj(*points):
    return np.array([points], dtype=float)


def test_episode_success_criterion():
    p = make_bicycle()
    z = [0.0, 0.0, 0.0, 0.0]
    ok = _traj([1.5, 0, 0, 0], [0.5, 0, 0, 0], z)
    not_in_target = _traj([1.5, 0, 0, 0], [0.5, 0, 0, 0], [0.2, 0, 0, 0])
    left_after_entering = _traj([1.5, 0, 0, 0], [2.2, 0, 0, 0], z)  # 2.2 > 1.05 * 2
    small_excursion = _traj([1.5, 0, 0, 0], [2.05, 0, 0, 0], z)  # within 1.05 x box
    outside_start_ok = _traj([2.9, 0, 0, 0], [1.0, 0, 0, 0], z)  # excursions before entry allowed
    nan = _traj([1.5, 0, 0, 0], [np.nan, 0, 0, 0], z)
    x = np.concatenate([ok, not_in_target, left_after_entering, small_excursion, outside_start_ok, nan])
    assert episode_success(p, x).tolist() == [True, False, False, True, True, False]


def test_never_entering_box_fails():
    p = make_bicycle()
    x = _traj([3.0, 0, 0, 0], [3.0, 0, 0, 0])
    assert not episode_success(p, x, target_set=(10, 10, 10, 10))[0]


def test_cost_diverged_and_summary():
    q, r = np.diag([1.0, 2.0]), np.diag([3.0])
    x = np.array([[[1.0, 1.0], [0.0, 1.0], [5.0, 5.0]]])
    u = np.array([[[1.0], [2.0]]])
    assert closed_loop_cost(x, u, q, r).tolist() == [3 + 3 + 2 + 12]
    x[0, 1, 0] = np.nan
    assert closed_loop_cost(x, u, q, r)[0] == np.inf
    p = make_bicycle()
    assert diverged(p, np.array([[0, 0, 0, 0], [25, 0, 0, 0], [np.inf, 0, 0, 0]])).tolist() == [False, True, True]
    s = summary(np.array([1.0, 2.0, 3.0, np.inf]))
    assert s["median"] == 2.5 and s["p95"] == np.inf
    assert json.loads(json.dumps(json_ready({"a": s, "b": np.float32(1.5)}), allow_nan=False)) == {
        "a": {"median": 2.5, "p95": None}, "b": 1.5}


def test_evaluation_states_seeded_and_regions():
    p = make_bicycle()
    a = evaluation_states(p, EvaluationConfig(episodes_inside=5, episodes_outside=7, seed=3))
    b = evaluation_states(p, EvaluationConfig(episodes_inside=5, episodes_outside=7, seed=3))
    c = evaluation_states(p, EvaluationConfig(episodes_inside=5, episodes_outside=7, seed=4))
    assert np.array_equal(a["inside"], b["inside"]) and np.array_equal(a["outside"], b["outside"])
    assert not np.array_equal(a["inside"], c["inside"])
    assert a["inside"].shape == (5, 4) and a["outside"].shape == (7, 4)
    assert p.in_box(a["inside"]).all() and not p.in_box(a["outside"]).any()
    assert p.in_box(a["outside"], 1.5).all()
    only_in = evaluation_states(p, EvaluationConfig(episodes_inside=2, episodes_outside=0))
    assert list(only_in) == ["inside"]
