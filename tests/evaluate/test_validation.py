"""Statistical validation: the bounds against hand-worked and tabulated values, the episodes
against the evaluator's success criterion, and `ampc validate` end to end."""

import json
import math
import numpy as np
import pyarrow.parquet as pq
import pytest

from ampc.errors import AmpcError
from ampc.evaluate import EvaluationConfig, clipped_lqr_act, evaluation_states
from ampc.evaluate.reference import mpc_reference
from ampc.evaluate.validation import (
    FAILURE_REASONS, clopper_pearson_lower_bound, failure_reasons, judge_episodes, hoeffding_lower_bound, samples_needed,
    validate, validation_states,
)
from ampc.parallel import SerialExecutor
from ampc.safety import SafetyConfig
from ampc.teacher import MPCConfig, MPCTeacher
from tests.inprocess import run_ampc

STEPS = 100  # enough for the MPC to reach the target set from inside


# ---------------------------------------------------------------------- the bounds
def test_hoeffding_hand_worked():
    # k = 95, N = 100, confidence 0.99: delta = 0.01, ln(1/delta) = ln 100 = 4.605170;
    # / (2 N) = 0.02302585; sqrt = 0.1517427; bound = 0.95 - 0.1517427 = 0.7982573.
    assert hoeffding_lower_bound(95, 100, 0.99) == pytest.approx(0.7982573, abs=1e-7)
    # k = N = 20, confidence 0.99: 1 - sqrt(4.605170 / 40) = 1 - 0.3393070 = 0.6606930.
    assert hoeffding_lower_bound(20, 20, 0.99) == pytest.approx(0.6606930, abs=1e-7)
    # k = 1, N = 10: 0.1 - sqrt(4.605170 / 20) = 0.1 - 0.4799 < 0: clipped to 0.
    assert hoeffding_lower_bound(1, 10, 0.99) == 0.0


def test_clopper_pearson_known_values():
    # 5 of 10: the exact two-sided 90% interval is (0.2224, 0.7776), so 0.2224 is the one-sided 95% bound.
    assert clopper_pearson_lower_bound(5, 10, 0.95) == pytest.approx(0.22244, abs=1e-5)
    # k = N: the bound solves p^N = delta, p = delta^(1/N) (20 of 20 at 99%: 0.01^(1/20) = 0.794328).
    assert clopper_pearson_lower_bound(20, 20, 0.99) == pytest.approx(0.01 ** (1 / 20), rel=1e-9)
    assert clopper_pearson_lower_bound(0, 10, 0.99) == 0.0
    for k in range(0, 101, 5):  # never looser than Hoeffding
        assert clopper_pearson_lower_bound(k, 100, 0.99) >= hoeffding_lower_bound(k, 100, 0.99) - 1e-12


def test_samples_needed():
    # ln(100) / (2 * 0.01^2) = 4.605170 / 0.0002 = 23025.85 -> 23026.
    assert samples_needed(0.01, 0.99) == 23026
    n = samples_needed(0.05, 0.95)  # ln(20) / 0.005 = 599.15 -> 600
    assert n == 600
    gap = lambda n: math.sqrt(math.log(20) / (2 * n))  # noqa: E731
    assert gap(n) <= 0.05 < gap(n - 1)


@pytest.mark.parametrize("call, message", [
    (lambda: hoeffding_lower_bound(5, 10, 1.0), "confidence"),
    (lambda: hoeffding_lower_bound(5, 10, 0.0), "confidence"),
    (lambda: clopper_pearson_lower_bound(5, 0, 0.9), "samples"),
    (lambda: clopper_pearson_lower_bound(11, 10, 0.9), "successes"),
    (lambda: samples_needed(0.0, 0.9), "margin"),
])
def test_bad_bound_inputs(call, message):
    with pytest.raises(AmpcError, match=message):
        call()


# ---------------------------------------------------------------------- states and episodes
def test_validation_states(bicycle):
    inside = validation_states(bicycle, 50, "inside", 0)
    outside = validation_states(bicycle, 50, "outside", 0)
    assert bicycle.in_box(inside).all() and not bicycle.in_box(outside).any()
    assert bicycle.in_box(outside, 1.5).all()
    np.testing.assert_array_equal(inside, validation_states(bicycle, 50, "inside", 0))
    np.testing.assert_array_equal(inside[:20], validation_states(bicycle, 20, "inside", 0))
    assert not np.allclose(inside, validation_states(bicycle, 50, "inside", 1))
    # not the evaluation's states, nor a learner's default_rng(seed) ones
    ev = evaluation_states(bicycle, EvaluationConfig(episodes_inside=50, episodes_outside=0))["inside"]
    learner = bicycle.state_box.mean(axis=1) + np.random.default_rng(0).uniform(-1, 1, (50, 4)) * [2, 2, 1, 1]
    assert not np.isin(inside, ev).any() and not np.isin(inside, learner).any()
    with pytest.raises(AmpcError, match="region"):
        validation_states(bicycle, 5, "middle", 0)


def test_failure_reasons(bicycle):
    t = np.linspace(1, 0, 11)[:, None]
    good = t * np.array([1.0, 1.0, 0.5, 0.5])  # from inside B to the origin
    nan = good.copy()
    nan[5, 0] = np.nan
    never = np.tile([3.0, 0.0, 0.0, 0.0], (11, 1))  # stays outside B
    leaves = good.copy()
    leaves[4] = [2.2, 0.0, 0.0, 0.0]  # 1.1 x B after entering B
    stuck = np.tile([0.5, 0.0, 0.0, 0.0], (11, 1))  # in B, never in the target set
    reasons = failure_reasons(bicycle, np.stack([good, nan, never, leaves, stuck]))
    assert list(reasons) == ["", "not_finite", "never_entered", "left_envelope", "missed_target"]
    assert set(reasons[1:]) == set(FAILURE_REASONS)
    judged = judge_episodes(bicycle, np.stack([good, nan, never, leaves, stuck]))
    assert judged.left_step.tolist() == [-1, -1, -1, 4, -1]  # the step of leaving, for left_envelope only
    assert judged.counts() == {"not_finite": 1, "never_entered": 1, "left_envelope": 1, "missed_target": 1}
    assert judged.left_steps() == {"min": 4, "median": 4.0, "max": 4}


# ---------------------------------------------------------------------- validate()
@pytest.fixture(scope="module")
def mpc_runs(bicycle):
    return {seed: validate("mpc", MPCTeacher.shared(bicycle, MPCConfig()), samples=20, seed=seed, steps=STEPS,
                           executor=SerialExecutor()) for seed in (0, 1)}


@pytest.mark.xdist_group("validation-mpc-runs")  # one worker builds the module fixture mpc_runs
def test_validate_the_mpc(bicycle, mpc_runs):
    ok = mpc_runs[1]
    assert (ok.samples, ok.successes, ok.success_rate) == (20, 20, 1.0)
    assert ok.hoeffding_lower_bound == pytest.approx(1 - math.sqrt(math.log(100) / 40))
    assert ok.clopper_pearson_lower_bound == pytest.approx(0.01 ** (1 / 20))
    d = ok.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["samples_needed"] == 23026 and d["failures"] == {r: 0 for r in FAILURE_REASONS}
    assert d["fallback"] is None and d["region"] == "inside" and d["steps"] == STEPS
    assert d["mpc_label_failures"] == 0


@pytest.mark.xdist_group("validation-mpc-runs")
def test_validate_matches_an_independent_closed_loop(bicycle, mpc_runs):
    """Seed 0 has one MPC failure (the MPC's state bounds are soft): the same episodes simulated
    by the evaluator's reference code fail in the same place, for the reason given."""
    run = mpc_runs[0]
    assert run.successes == 19 and list(run.reasons[~run.success]) == ["left_envelope"]
    ref = mpc_reference(MPCTeacher.shared(bicycle, MPCConfig()), run.initial_states, STEPS, SerialExecutor(), cache=False)
    from ampc.evaluate import episode_success

    np.testing.assert_array_equal(episode_success(bicycle, ref.states), run.success)
    bad = np.flatnonzero(~run.success)[0]
    assert not bicycle.in_box(ref.states[bad], 1.05).all()  # it does leave 1.05 x B
    np.testing.assert_allclose(ref.states[:, -1], run.final_states)
    table = run.failing_table(bicycle.state_names)
    assert table.num_rows == 1 and table.column("episode").to_pylist() == [bad]
    assert table.column("reason").to_pylist() == ["left_envelope"]
    left = table.column("left_step").to_pylist()[0]  # the step of leaving: outside 1.05 x B there, inside before
    assert not bicycle.in_box(ref.states[bad, left], 1.05) and bicycle.in_box(ref.states[bad, :left], 1.05).all()
    assert run.to_dict()["left_envelope_step"] == {"min": left, "median": float(left), "max": left}
    np.testing.assert_array_equal(table.column("y").to_numpy(), run.initial_states[[bad], 0])


def test_validate_a_policy_with_and_without_fallback(bicycle):
    teacher = (MPCTeacher.shared(bicycle, MPCConfig()))
    lqr = clipped_lqr_act(teacher)
    kw = dict(samples=20, seed=0, steps=STEPS, executor=SerialExecutor(), chunk_episodes=7)
    plain = validate(lqr, MPCTeacher.shared(bicycle, MPCConfig()), **kw)
    safe = validate(lqr, MPCTeacher.shared(bicycle, MPCConfig()), safety=SafetyConfig(), **kw)
    assert plain.success_rate < 1.0 and plain.fallback_steps is None and plain.mpc_label_failures is None
    assert safe.mpc_label_failures == 0
    assert safe.success_rate > plain.success_rate
    assert 0 < safe.fallback["fallback_rate"] < 0.05 and safe.fallback["episodes_with_fallback"] >= 1
    assert safe.fallback["episodes_with_fallback"] == int(np.sum(safe.fallback_steps > 0))
    assert safe.fallback["fallback_rate"] == pytest.approx(safe.fallback_steps.sum() / (20 * STEPS))
    np.testing.assert_array_equal(plain.initial_states, safe.initial_states)
    # chunking does not change the outcome
    whole = validate(lqr, MPCTeacher.shared(bicycle, MPCConfig()), **{**kw, "chunk_episodes": None})
    np.testing.assert_array_equal(whole.success, plain.success)


def test_validate_refuses(bicycle):
    with pytest.raises(AmpcError, match="needs none"):
        validate("mpc", MPCTeacher.shared(bicycle, MPCConfig()), samples=2, safety=SafetyConfig())
    with pytest.raises(AmpcError, match="samples"):
        validate("mpc", MPCTeacher.shared(bicycle, MPCConfig()), samples=0)
    with pytest.raises(AmpcError, match="confidence"):
        validate("mpc", MPCTeacher.shared(bicycle, MPCConfig()), samples=2, confidence=1.0)
    with pytest.raises(AmpcError, match="unknown controller"):
        validate("lqr", MPCTeacher.shared(bicycle, MPCConfig()), samples=2)


# ---------------------------------------------------------------------- the CLI
def ampc(*args):
    return run_ampc(*args)  # the command line in this process: no 4 s interpreter start per call


@pytest.mark.parametrize("args, message", [
    (["--samples", "0"], "samples must be at least 1"),
    (["--samples", "5", "--confidence", "1.5"], "confidence"),
    (["--samples", "5", "--confidence", "0"], "confidence"),
    (["--samples", "5", "--region", "middle"], "unknown region"),
    (["--samples", "5", "--fallback"], "needs none"),
    (["--samples", "5", "--margin", "2"], "margin"),
])
def test_cli_bad_inputs(tmp_path, args, message):
    rc, _, err = ampc("validate", "--policy", "mpc", "--out", tmp_path / "v", *args)
    assert rc == 2, err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("error:"), err
    assert message in lines[0]
    assert not (tmp_path / "v").exists()


def test_cli_validates_a_saved_policy(tmp_path, bicycle):
    """An untrained network (a broken policy) fails alone and succeeds with the MPC as fallback;
    the plain run goes through the library's validate_run, the monitored one through the CLI."""
    from ampc.run.saved import validate_run
    from ampc.policy import Policy, read_sidecar, save_policy

    save_policy(Policy.from_plant(bicycle, hidden=(16, 16), seed=3), tmp_path / "pol")
    common = dict(samples=8, steps=STEPS, seed=1)  # the MPC succeeds from seed 1's starts
    validate_run(tmp_path / "pol", tmp_path / "plain", workers=1, **common)
    rc, stdout, err = ampc("validate", "--policy", tmp_path / "pol", "--samples", 8, "--steps", STEPS, "--seed", 1,
                           "--workers", 1, "--quiet", "--out", tmp_path / "safe", "--fallback")
    assert rc == 0, err
    assert "Hoeffding lower bound" in stdout and "MPC fallback rate" in stdout
    for name in ("plain", "safe"):
        out = tmp_path / name
        v = json.loads((out / "validation.json").read_text())
        assert v["samples"] == 8 and v["steps"] == STEPS and v["plant"] == "bicycle" and v["seed"] == 1
        assert v["policy"]["sha256"] == read_sidecar(tmp_path / "pol")["weights"]["sha256"]
        assert v["hoeffding_lower_bound"] == pytest.approx(
            hoeffding_lower_bound(v["successes"], 8, 0.99)) and v["confidence"] == 0.99
        failing = pq.read_table(out / "failing_states.parquet")
        assert failing.num_rows == 8 - v["successes"]
        assert set(failing.column("reason").to_pylist()) <= set(FAILURE_REASONS)
        assert sum(v["failures"].values()) == failing.num_rows
        html = (out / "report.html").read_text()
        assert "Clopper-Pearson" in html and f"{v['hoeffding_lower_bound']:.4g}" in html
        if name == "safe":
            assert v["successes"] == 8 and v["fallback"]["fallback_rate"] > 0.05
            assert "fallback_steps" in failing.column_names and "safety monitor" in html
        else:
            assert v["successes"] < 8 and v["fallback"] is None and failing.num_rows > 0


def _braking_bound(x0, horizon, dt=0.1, a=10.0, half=2.0):
    """The double integrator's smallest position excursion over k = 1..H: no admissible control
    keeps p_k below p0 + v0 t - a t^2 / 2 (or above p0 + v0 t + a t^2 / 2), and full braking
    then holding attains it."""
    t = dt * np.arange(1, horizon + 1)
    worst = [max(np.max(p + v * t - a * t ** 2 / 2), -np.min(p + v * t + a * t ** 2 / 2)) / half
             for p, v in ((x0[0], x0[1]), (x0[2], x0[3]))]
    return max(worst)


def test_validation_finds_the_starts_no_controller_holds():
    """A zero policy on the double integrator fails every start; the check tells which of them
    any controller would fail too, exactly as the braking bound says."""
    import dataclasses

    from ampc.plants import make_double_integrator

    # |a| <= 2 instead of 10, so that a good share of the box's starts overshoot it
    di = dataclasses.replace(make_double_integrator(), control_bounds=[[-2.0, 2.0], [-2.0, 2.0]])
    horizon = 15
    v = validate(lambda x: np.zeros((len(x), 2)), MPCTeacher.shared(di, MPCConfig()), samples=40, seed=4, steps=30,
                 executor=SerialExecutor(), holdable_horizon=horizon, holdable_random_guesses=2)
    assert v.successes == 0
    bound = np.array([_braking_bound(x, horizon, a=2.0) for x in v.initial_states])
    assert np.any(bound > 1.1) and np.any(bound < 1.0)  # both kinds occur in the sample
    clear = np.abs(bound - 1.05) > 1e-6
    np.testing.assert_array_equal(v.holdable[clear], bound[clear] <= 1.05)
    unheld = ~v.holdable
    np.testing.assert_allclose(v.excursion[unheld], bound[unheld], atol=1e-6)
    d = v.to_dict()
    assert d["unholdable"] == int(unheld.sum()) and d["success_upper_bound"] == pytest.approx(1 - unheld.mean())
    assert d["success_rate_holdable"] == 0.0
    table = v.failing_table(di.state_names)
    assert table.column("holdable").to_pylist() == v.holdable.tolist()
    outside = validate(lambda x: np.zeros((len(x), 2)), MPCTeacher.shared(di, MPCConfig()), samples=5, seed=4, steps=30,
                       region="outside", executor=SerialExecutor())
    assert outside.holdable is None and outside.to_dict()["success_upper_bound"] is None


# ---------------------------------------------------------------------- cost, constraints, pairing
@pytest.mark.xdist_group("validation-mpc-runs")
def test_validation_records_each_episodes_cost_and_time_outside_the_box(bicycle, mpc_runs):
    """Each episode's closed-loop cost is sum_t x'Qx + u'Ru of the same episodes simulated by the
    reference code, and its steps outside B after entering it a hand count; the summary and the
    episodes file agree with them."""
    from ampc.teacher import quadratic_weights

    run = mpc_runs[0]
    teacher = MPCTeacher.shared(bicycle, MPCConfig())
    ref = mpc_reference(teacher, run.initial_states, STEPS, SerialExecutor(), cache=False)
    q, r, _ = quadratic_weights(teacher)
    cost = [sum(x @ q @ x + u @ r @ u for x, u in zip(ref.states[i, :-1], ref.controls[i])) for i in range(run.samples)]
    np.testing.assert_allclose(run.cost, cost, rtol=1e-9)
    counts = []
    for states in ref.states:
        inside = [bool(bicycle.in_box(x)) for x in states]
        first = inside.index(True) if True in inside else len(inside)
        counts.append(sum(not s for s in inside[first:]))
    np.testing.assert_array_equal(run.outside_box_steps, counts)
    bad = np.flatnonzero(~run.success)[0]  # the episode leaving 1.05 x B is outside B for some steps
    assert run.outside_box_steps[bad] > 0 and run.path_steps is None
    d = run.to_dict()
    assert d["closed_loop_cost"]["sum"] == pytest.approx(sum(cost)) and d["closed_loop_cost"]["non_finite"] == 0
    assert d["closed_loop_cost"]["median"] == pytest.approx(np.median(cost))
    assert d["constraint_violations"] == {"episodes_outside_box": int(np.sum(np.array(counts) > 0)),
                                          "steps_outside_box": int(sum(counts))}
    table = run.episodes_table()
    assert table.column("episode").to_pylist() == list(range(run.samples))
    np.testing.assert_array_equal(table.column("success").to_numpy(zero_copy_only=False), run.success)


def test_path_violations_are_counted_at_the_applied_steps(bicycle):
    """``y <= 0.5``: a hand-made closed loop violates it at steps 2 and 3 by 0.1 and 0.3; the
    measured start (step 0, at y = 0.9) is not counted unless the constraint says ``stages="all"``."""
    import types

    import casadi as ca
    from ampc.evaluate.evaluator import path_violations
    from ampc.ocp import OCP, PathConstraint

    states = np.zeros((2, 6, bicycle.nx))
    states[0, :, 0] = [0.9, 0.2, 0.6, 0.8, 0.5, 0.0]
    states[1, 3] = np.nan
    controls = np.zeros((2, 5, bicycle.nu))
    for stages, steps0 in (("path", 2), ("all", 3)):
        ocp = OCP(bicycle, constraints=(PathConstraint(lambda x, u, p: x[0] - 0.5, stages=stages),
                                        PathConstraint(lambda x, u, p: ca.vertcat(u[0] - 9.0, -u[0] - 9.0))))
        found = path_violations(types.SimpleNamespace(ocp=ocp), states, controls)
        assert found["steps"].tolist() == [steps0, -1]  # the second episode is not finite
        assert found["largest"][0] == pytest.approx(0.4 if stages == "all" else 0.3) and np.isnan(found["largest"][1])
    assert path_violations(types.SimpleNamespace(ocp=OCP(bicycle)), states, controls) is None


def _episodes(success, cost):
    return {"episode": np.arange(len(success)), "success": np.asarray(success), "cost": np.asarray(cost, dtype=float)}


def test_a_paired_comparison_counts_starts_and_ratios_of_costs():
    from ampc.evaluate.validation import compare_validations

    meta = {"plant": "bicycle", "region": "inside", "seed": 0, "samples": 4, "steps": 10}
    mine = _episodes([True, False, True, True], [1.0, 9.0, 3.0, np.inf])
    mpc = _episodes([True, True, False, True], [2.0, 3.0, 3.0, 1.0])
    out = compare_validations({**meta, "constraint_violations": {"episodes_outside_box": 1}}, mine, meta, mpc)
    assert (out["lost"], out["gained"]) == (1, 1)
    ratio = out["cost_ratio"]  # the three starts with finite costs: ratios 0.5, 3, 1
    assert ratio["starts"] == 3 and ratio["median"] == pytest.approx(1.0) and ratio["sum"] == pytest.approx(13 / 8)
    assert ratio["both_succeed"] == {"starts": 1, "median": 0.5, "p95": 0.5, "sum": 0.5}
    assert out["constraint_violations"] == {"this": {"episodes_outside_box": 1}, "reference": None}
    mine["penalty"], mpc["penalty"] = np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0, 1.0])
    priced = compare_validations(meta, mine, meta, mpc)["cost_with_penalty_ratio"]  # 2/2, 9/3, 3/4
    assert priced["starts"] == 3 and priced["median"] == pytest.approx(1.0) and priced["sum"] == pytest.approx(14 / 9)
    with pytest.raises(AmpcError, match="differ in seed, steps"):
        compare_validations(meta, mine, {**meta, "seed": 1, "steps": 20}, mpc)


def test_cli_pairs_a_validation_with_the_mpcs_on_the_same_starts(tmp_path, bicycle):
    from ampc.policy import Policy, save_policy

    save_policy(Policy.from_plant(bicycle, hidden=(16, 16), seed=3), tmp_path / "pol")
    common = ("--samples", 6, "--steps", 40, "--workers", 1, "--quiet")
    rc, _, err = ampc("validate", "--policy", "mpc", *common, "--out", tmp_path / "mpc")
    assert rc == 0, err
    rc, stdout, err = ampc("validate", "--policy", tmp_path / "pol", *common, "--out", tmp_path / "pol-v",
                           "--against", tmp_path / "mpc")
    assert rc == 0, err
    assert "starts lost / gained" in stdout
    v, ref = (json.loads((tmp_path / d / "validation.json").read_text()) for d in ("pol-v", "mpc"))
    ok, ref_ok = (pq.read_table(tmp_path / d / "episodes.parquet").column("success").to_numpy(zero_copy_only=False)
                  for d in ("pol-v", "mpc"))
    assert v["comparison"]["lost"] == int(np.sum(ref_ok & ~ok)) and v["comparison"]["gained"] == int(np.sum(ok & ~ref_ok))
    assert "Paired start by start" in (tmp_path / "pol-v" / "report.html").read_text()
    # other starts, or no validation there: one line, before any work
    for args, message in ((("--samples", 7, "--workers", 1), "validated on other starts: samples (6 there)"),
                          (("--samples", 6, "--steps", 41, "--workers", 1), "steps (40 there, 41 here)")):
        rc, _, err = ampc("validate", "--policy", tmp_path / "pol", *args, "--out", tmp_path / "bad",
                          "--against", tmp_path / "mpc")
        assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "bad" / "validation.json").exists()
    rc, _, err = ampc("validate", "--policy", "mpc", "--samples", 6, "--out", tmp_path / "bad", "--against", tmp_path)
    assert rc == 2 and "holds no validation.json" in err
    # a validation already there is not replaced silently
    before = (tmp_path / "pol-v" / "validation.json").read_text()
    rc, _, err = ampc("validate", "--policy", "mpc", *common, "--out", tmp_path / "pol-v")
    assert rc == 2 and "already holds a validation" in err and "--force" in err, err
    assert (tmp_path / "pol-v" / "validation.json").read_text() == before
    rc, _, err = ampc("validate", "--policy", "mpc", *common, "--out", tmp_path / "pol-v", "--force")
    assert rc == 0, err
    assert json.loads((tmp_path / "pol-v" / "validation.json").read_text())["policy"]["path"] == "mpc"


def test_soft_penalties_price_the_closed_loop_as_the_ocp_does(bicycle):
    """The soft box (1e3 s^2 + 1e2 s) on x_1..x_T and a soft path constraint with its own weights:
    a hand-made episode is outside B by 0.1 in y at step 2 only (its start, far outside, does not
    count) and violates ``y <= 0.5`` by 1.6 and 0.3 at steps 2 and 3 (``stages="path"``: not at
    the start)."""
    import types

    from ampc.evaluate.evaluator import episode_penalties
    from ampc.ocp import OCP, PathConstraint

    states = np.zeros((1, 6, bicycle.nx))
    states[0, :, 0] = [3.0, 0.2, 2.1, 0.8, 0.5, 0.0]
    controls = np.zeros((1, 5, bicycle.nu))
    box = 1e3 * 0.1 ** 2 + 1e2 * 0.1
    ocp = OCP(bicycle)
    assert episode_penalties(types.SimpleNamespace(ocp=ocp), states, controls) == pytest.approx([box])
    wall = PathConstraint(lambda x, u, p: x[0] - 0.5, soft=True, slack_quadratic=10.0, slack_linear=1.0)
    ocp = OCP(bicycle, constraints=(wall,))
    path = 10.0 * (1.6 ** 2 + 0.3 ** 2) + 1.0 * (1.6 + 0.3)  # steps 2 (y = 2.1) and 3 (y = 0.8)
    assert episode_penalties(types.SimpleNamespace(ocp=ocp), states, controls) == pytest.approx([box + path])
    hard = OCP(bicycle, state_bounds="hard", constraints=(PathConstraint(lambda x, u, p: x[0] - 0.5),))
    assert episode_penalties(types.SimpleNamespace(ocp=hard), states, controls) is None
