"""The safety monitor: each check on hand-made states, only flagged rows reach the MPC, and the
monitored closed loop of broken and of good policies."""

import json

import numpy as np
import pytest

from ampc.data.sampling import sample_initial_states
from ampc.errors import AmpcError
from ampc.evaluate import clipped_lqr_act, episode_success
from ampc.safety import REASONS, SafetyConfig, SafetyMonitor, monitored_rollout
from ampc.sim import rollout
from ampc.teacher import MPCConfig, MPCTeacher

STEPS = 100


@pytest.fixture(scope="module")
def teacher(bicycle):
    return (MPCTeacher.shared(bicycle, MPCConfig()))


@pytest.fixture(scope="module")
def starts(bicycle):
    return sample_initial_states(bicycle, 10, "inside", np.random.default_rng(0))


def zeros(x):
    return np.zeros((len(x), 2))


def full_throttle(x):
    return np.full((len(x), 2), 10.0)


def test_config_checks_and_json():
    assert SafetyConfig().to_dict() == {"region_scale": 1.0, "region_box": None, "next_state_scale": 1.05,
                                        "progress_rate": 0.5, "lookahead": 1}
    box = SafetyConfig(region_box=[[-1, 1], [-1, 1], [-0.5, 0.5], [-0.5, 0.5]])
    assert box.region_box[2] == (-0.5, 0.5)
    json.dumps(box.to_dict())
    for bad in (dict(region_scale=0.0), dict(region_scale=float("nan")), dict(next_state_scale=-1.0),
                dict(progress_rate=-0.1), dict(region_box=[[1, -1]] * 4), dict(region_box=[1, 2, 3]),
                dict(lookahead=0), dict(lookahead=2.5)):
        with pytest.raises(AmpcError):
            SafetyConfig(**bad)


def test_lookahead_sees_an_exit_the_next_state_does_not(bicycle, teacher):
    """Full throttle and steering rate from the origin: the next state (v = gamma = 1) lies in B,
    the one after (v = gamma = 2) beyond 1.05 x B.  One step of look-ahead passes it; two steps
    (the policy's own closed loop on the model) flag it.  Zero controls hold the origin for ever."""
    origin = np.zeros((1, 4))
    no_progress = dict(progress_rate=None)
    one = SafetyMonitor(policy=full_throttle, teacher=teacher, config=SafetyConfig(**no_progress))
    assert not one.check(origin, full_throttle(origin))["next_state"].any()
    for h in (2, 5):
        ahead = SafetyMonitor(policy=full_throttle, teacher=teacher, config=SafetyConfig(lookahead=h, **no_progress))
        assert ahead.check(origin, full_throttle(origin))["next_state"].all()
    calls = []

    def counted_zeros(x):
        calls.append(len(x))
        return zeros(x)

    still = SafetyMonitor(policy=counted_zeros, teacher=teacher, config=SafetyConfig(lookahead=10, **no_progress))
    rows = np.array([[0.0, 0, 0, 0], [2.5, 0, 0, 0]])  # the second's next state is already out
    np.testing.assert_array_equal(still.check(rows, zeros(rows))["next_state"], [False, True])
    assert calls == [1] * 9  # 9 more steps of the policy, only for the row that was still inside


def test_region_check(bicycle, teacher):
    m = SafetyMonitor(policy=zeros, teacher=teacher)
    x = np.array([[1.9, 0, 0, 0], [2.1, 0, 0, 0], [0, 0, 0, -1.01]])
    np.testing.assert_array_equal(m.check(x, np.zeros((3, 2)))["region"], [False, True, True])
    wide = SafetyMonitor(policy=zeros, teacher=teacher, config=SafetyConfig(region_scale=1.1))
    np.testing.assert_array_equal(wide.check(x, np.zeros((3, 2)))["region"], [False, False, False])
    small = SafetyMonitor(policy=zeros, teacher=teacher,
                          config=SafetyConfig(region_box=[[-1, 1], [-2, 2], [-1, 1], [-1, 1]]))
    np.testing.assert_array_equal(small.check(x, np.zeros((3, 2)))["region"], [True, True, True])
    with pytest.raises(AmpcError, match="pairs"):
        SafetyMonitor(policy=zeros, teacher=teacher, config=SafetyConfig(region_box=[[-1, 1]] * 3))


def test_next_state_check(bicycle, teacher):
    # y = 1.95, heading out (theta = 1 rad, gamma = 0, so theta stays), v = 1 (speed 2 m/s).  Full
    # acceleration (+10) takes the speed from 2 to 3 m/s over the 0.1 s step (mean 2.5): y ends at
    # 1.95 + 0.1 * 2.5 * sin(1) = 2.160 > 1.05 * 2 = 2.1.  Full braking (-10) takes it from 2 to 1
    # (mean 1.5): y ends at 1.95 + 0.1 * 1.5 * sin(1) = 2.076 < 2.1.
    x = np.array([[1.95, 1.0, 1.0, 0.0], [1.95, 1.0, 1.0, 0.0]])
    u = np.array([[10.0, 0.0], [-10.0, 0.0]])
    y_next = bicycle.step(x, u)[:, 0]
    assert y_next[0] == pytest.approx(2.160, abs=1e-3) and y_next[1] == pytest.approx(2.076, abs=1e-3)
    m = SafetyMonitor(policy=zeros, teacher=teacher)
    np.testing.assert_array_equal(m.check(x, u)["next_state"], [True, False])
    looser = SafetyMonitor(policy=zeros, teacher=teacher, config=SafetyConfig(next_state_scale=1.1))
    np.testing.assert_array_equal(looser.check(x, u)["next_state"], [False, False])
    off = SafetyMonitor(policy=zeros, teacher=teacher, config=SafetyConfig(next_state_scale=None))
    assert not off.check(x, u)["next_state"].any()


def test_progress_check(bicycle, teacher):
    m = SafetyMonitor(policy=zeros, teacher=teacher)
    k = np.asarray(teacher.K)
    far = np.array([[1.0, 0.0, 0.0, 0.0]])  # outside the target set; zero control leaves it in place
    assert m.check(far, np.zeros((1, 2)))["progress"].all()  # V does not fall
    assert not m.check(far, -far @ k.T)["progress"].any()  # the LQR step lowers V by more than 0.5 l
    # The terminal ellipsoid x' P x <= c: c is the largest level inside the target set, so the
    # ellipsoid touches T's face in one state (here v: c = 0.1^2 / (P^-1)_vv) and lies in T.
    p_inv = np.linalg.inv(teacher.P)
    extent = np.sqrt(m.terminal_level * np.diag(p_inv))
    assert np.all(extent <= np.asarray(bicycle.target_set) + 1e-12)
    assert np.isclose(extent, bicycle.target_set).any()
    in_omega = np.array([[0.02, 0.0, 0.0, 0.0]])  # V = 7.46 * 0.02^2 = 0.003 < c = 0.0064
    assert in_omega[0] @ teacher.P @ in_omega[0] < m.terminal_level
    assert not m.check(in_omega, np.zeros((1, 2)))["progress"].any()  # zero control holds it there
    in_t_only = np.array([[0.05, 0.0, 0.0, 0.0]])  # in T, V = 0.019 > c: zero control must not hold it
    assert m.check(in_t_only, np.zeros((1, 2)))["progress"].all()
    leaving = np.array([[0.0, 0.0, 0.0, 0.05]])  # in Omega; +10 on u2 takes gamma to 1.05
    assert m.check(leaving, np.array([[0.0, 10.0]]))["progress"].all()
    off = SafetyMonitor(policy=zeros, teacher=teacher, config=SafetyConfig(progress_rate=None))
    assert not off.check(far, np.zeros((1, 2)))["progress"].any()
    nan = m.check(far, np.full((1, 2), np.nan))
    assert nan["next_state"].all() and nan["progress"].all()


def test_only_flagged_rows_reach_the_mpc_and_counters(bicycle, teacher):
    seen = []

    def spy(states):
        seen.append(states.copy())
        return teacher.label(states)

    x = np.array([[0.02, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [2.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.01, 0.0]])
    m = SafetyMonitor(policy=zeros, teacher=teacher, label=spy)
    d = m.decide(x)
    np.testing.assert_array_equal(d.fallback, [False, True, True, False])
    np.testing.assert_array_equal(d.reasons["region"], [False, False, True, False])
    assert len(seen) == 1 and np.array_equal(seen[0], x[[1, 2]])
    np.testing.assert_array_equal(d.controls[[0, 3]], 0.0)
    np.testing.assert_allclose(d.controls[[1, 2]], teacher.label(x[[1, 2]]).controls)
    assert np.abs(d.controls[1]).max() > 0.1
    np.testing.assert_array_equal(m.act(x[0]), [0.0, 0.0])  # one state in, one control out
    c = m.counters
    assert (c.calls, c.steps, c.fallbacks, c.mpc_failures) == (2, 5, 2, 0)
    assert c.by_reason == {"region": 1, "next_state": 1, "progress": 2} and c.fallback_rate == 0.4
    m.reset()
    assert m.counters.steps == 0 and m.counters.by_reason == {r: 0 for r in REASONS}
    assert np.isnan(m.counters.fallback_rate)
    with pytest.raises(AmpcError, match="shape"):
        m.decide(np.zeros((2, 3)))
    with pytest.raises(AmpcError, match="callable"):
        SafetyMonitor(policy="lqr", teacher=teacher)


def test_deterministic(bicycle, teacher, starts):
    a = monitored_rollout(SafetyMonitor(policy=zeros, teacher=teacher), starts[:3], 40)
    b = monitored_rollout(SafetyMonitor(policy=zeros, teacher=teacher), starts[:3], 40)
    np.testing.assert_array_equal(a.rollout.states, b.rollout.states)
    np.testing.assert_array_equal(a.fallback, b.fallback)


@pytest.mark.parametrize("policy, min_rate", [(full_throttle, 0.9), (zeros, 0.03)])
def test_broken_policy_is_rescued(bicycle, teacher, starts, policy, min_rate):
    """Alone the policy never succeeds; monitored it succeeds wherever the MPC does."""
    mpc_ok = episode_success(bicycle, rollout(teacher.label, bicycle, starts, STEPS).states)
    assert mpc_ok.all()  # the premise: the MPC succeeds from these starts
    assert not episode_success(bicycle, rollout(policy, bicycle, starts, STEPS).states).any()
    monitor = SafetyMonitor(policy=policy, teacher=teacher)
    run = monitored_rollout(monitor, starts, STEPS)
    assert episode_success(bicycle, run.rollout.states).all()
    s = run.summary()
    assert s["fallback_rate"] > min_rate and s["episodes_with_fallback"] == len(starts)
    assert s["fallback_reasons"]["progress"] > 0.5 * s["fallback_rate"]  # progress is what catches it
    assert monitor.counters.fallback_rate == pytest.approx(s["fallback_rate"])
    assert run.fallback.shape == (len(starts), STEPS)


def test_good_policies_rarely_fall_back(bicycle, teacher, starts):
    """The MPC's own control passes the checks almost always; the clipped LQR law mostly, and
    the monitor turns its failures into successes."""
    mpc_as_policy = monitored_rollout(SafetyMonitor(policy=teacher.act, teacher=teacher), starts, STEPS)
    assert mpc_as_policy.summary()["fallback_rate"] < 0.005
    assert episode_success(bicycle, mpc_as_policy.rollout.states).all()
    lqr = clipped_lqr_act(teacher)
    plain = episode_success(bicycle, rollout(lqr, bicycle, starts, STEPS).states)
    run = monitored_rollout(SafetyMonitor(policy=lqr, teacher=teacher), starts, STEPS)
    assert run.summary()["fallback_rate"] < 0.02
    assert plain.mean() < 1.0 and episode_success(bicycle, run.rollout.states).all()
