"""ampc.evaluate.holdable: the smallest excursion from a start, and the success rate's upper bound.

The double integrator (box +-2, |a| <= 10, dt 0.1, RK4 exact) gives exact answers: from position
p at the box edge moving outward at speed v, full braking is the best any control can do for the
position at every step (p_k >= p0 + v t_k - 5 t_k^2 for every admissible control), so the
smallest excursion is max_k of that over the half-width 2, reached at t = v / 10.
"""

import numpy as np
import pytest

from ampc.evaluate import EvaluationConfig, evaluate
from ampc.evaluate.holdable import check_starts, min_excursion, relative_excursion, rollout_controls
from ampc.evaluate.config import evaluation_states
from ampc.evaluate.metrics import episode_success
from ampc.plants import make_bicycle, make_double_integrator
from ampc.teacher import MPCConfig, MPCTeacher


@pytest.fixture(scope="module")
def di():
    return make_double_integrator()


@pytest.mark.parametrize("speed, expected", [(2.0, 2.2 / 2), (1.0, 2.05 / 2)])
def test_braking_bound_is_found_exactly(di, speed, expected):
    e = min_excursion(di, np.array([2.0, speed, 0.0, 0.0]), horizon=20, random_guesses=4)
    assert e.excursion == pytest.approx(expected, abs=1e-6)
    assert e.holdable == (expected <= 1.05)
    assert e.solves >= 1


def test_the_origin_is_held_at_zero_excursion(di):
    assert min_excursion(di, np.zeros(4), horizon=10, random_guesses=0).excursion < 1e-6


def test_result_is_a_function_of_the_arguments(di):
    x0 = np.array([1.9, 1.5, -1.0, 0.5])
    a = min_excursion(di, x0, horizon=15, random_guesses=6, seed=3)
    b = min_excursion(di, x0, horizon=15, random_guesses=6, seed=3)
    assert a == b


def test_batched_rollout_matches_single(di):
    rng = np.random.default_rng(0)
    u = rng.uniform(-10, 10, size=(3, 7, 2))
    x0 = np.array([0.5, -1.0, 0.2, 0.0])
    batch = rollout_controls(di, x0, u)
    assert batch.shape == (3, 8, 4)
    for g in range(3):
        assert np.allclose(batch[g], rollout_controls(di, x0, u[g]))
    assert relative_excursion(di, np.array([[2.0, 0, 0, 0], [0, -3.0, 0, 0]])).tolist() == [1.0, 1.5]


def test_check_starts_trusts_successes_and_checks_failures(di):
    starts = np.array([[2.0, 2.0, 0.0, 0.0], [2.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    steps = 12
    states = np.repeat(starts[:, None, :], steps + 1, axis=1)  # placeholder trajectories
    controls = np.zeros((3, steps, 2))
    out = check_starts(di, states, controls, np.array([False, False, True]), horizon=steps, random_guesses=2)
    assert out["checked"] == [0, 1]  # the success is its own witness
    assert out["unholdable"] == [0]
    assert out["holdable"] == [False, True, True]
    assert out["excursion"][0] == pytest.approx(1.1, abs=1e-6)
    assert out["success_upper_bound"] == pytest.approx(2 / 3)


def test_check_starts_in_workers_equals_one_by_one(di):
    """The failing starts' problems solved in a pool's workers give what the same solves give here,
    in the starts' order (each start has its own seed), with one progress step per start."""
    from ampc.parallel import make_executor

    starts = np.array([[2.0, 2.0, 0.0, 0.0], [2.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [-2.0, -1.5, 1.0, 0.0],
                       [1.9, 1.8, -1.0, 0.5]])
    steps = 12
    states = np.repeat(starts[:, None, :], steps + 1, axis=1)
    controls = np.zeros((len(starts), steps, 2))
    succeeded = np.array([False, False, True, False, False])
    here = check_starts(di, states, controls, succeeded, horizon=steps, random_guesses=3, seed=4)
    ticks = []
    with make_executor(2) as executor:
        pooled = check_starts(di, states, controls, succeeded, horizon=steps, random_guesses=3, seed=4,
                              executor=executor, advance=ticks.append)
    assert pooled == here and here["checked"] == [0, 1, 3, 4] and ticks == [1, 1, 1, 1]


def test_check_starts_refuses_outside_starts(di):
    x = np.full((1, 3, 4), 3.0)
    with pytest.raises(ValueError, match="training box"):
        check_starts(di, x, np.zeros((1, 2, 2)), np.array([False]))


def test_bicycle_evaluation_start_23_cannot_be_held():
    """Start 23 of the default evaluation's inside states (seed 0): every controller fails it."""
    plant = make_bicycle()
    x0 = evaluation_states(plant, EvaluationConfig())["inside"][23]
    e = min_excursion(plant, x0, random_guesses=8)
    assert not e.holdable and 1.05 < e.excursion < 1.06


def test_evaluator_reports_the_upper_bound(di, tmp_path):
    starts = {"inside": np.array([[2.0, 2.0, 0.0, 0.0], [1.0, 0.0, -1.0, 0.0], [0.5, 0.5, 0.5, 0.5]])}
    cfg = EvaluationConfig(steps=40, workers=1, timing_samples=2, holdable_horizon=20, holdable_random_guesses=2)

    def zeros(x):
        return np.zeros((len(x), 2))

    ev = evaluate(zeros, MPCTeacher.shared(di, MPCConfig()), cfg, states=starts, cache_dir=tmp_path)
    mpc, pol = ev["mpc"]["inside"], ev["policy"]["inside"]
    ok = episode_success(di, ev.rollouts["inside"]["mpc"].states)
    assert ok.tolist() == [False, True, True]  # the MPC cannot hold the first start either
    assert mpc["holdable"]["unholdable"] == [0]
    assert pol["success_upper_bound"] == pytest.approx(2 / 3)
    assert mpc["success_rate_holdable"] == 1.0
    assert pol["success_rate_holdable"] == 0.0  # zero control never reaches the target
    assert pol["failed_holdable_episodes"] == [1, 2] and mpc["failed_holdable_episodes"] == []
    from ampc.evaluate import metrics_tables

    caption, header, rows = metrics_tables(ev.metrics)[0]
    cells = dict(zip(header, rows[0]))
    assert cells["upper bound"] == pytest.approx(2 / 3) and cells["policy's failures on holdable starts"] == "1, 2"
    off = evaluate(zeros, MPCTeacher.shared(di, MPCConfig()), EvaluationConfig(steps=40, workers=1, timing_samples=2,
                                                            holdable_horizon=0),
                   states=starts, cache_dir=tmp_path)
    assert "holdable" not in off["mpc"]["inside"] and "success_upper_bound" not in off["policy"]["inside"]


def test_success_upper_bound_of_the_bicycle_evaluation(tmp_path):
    """The first 30 of the default inside evaluation starts hold start 23, which no controller keeps
    in 1.05 x B: the ceiling is 29 / 30 and the MPC stays at or under it."""
    from ampc.evaluate import success_upper_bound

    cfg = EvaluationConfig(episodes_inside=30, episodes_outside=0, steps=60, workers=1, holdable_random_guesses=8)
    first = evaluation_states(make_bicycle(), cfg)["inside"]
    np.testing.assert_array_equal(first, evaluation_states(make_bicycle(), EvaluationConfig())["inside"][:30])
    out = success_upper_bound(MPCTeacher.shared(make_bicycle(), MPCConfig()), cfg, cache_dir=tmp_path)
    assert out["unholdable"] == [23] and 23 in out["checked"]
    assert out["success_upper_bound"] == pytest.approx(29 / 30)
    assert out["mpc_success_rate"] <= out["success_upper_bound"] and out["episodes"] == 30
