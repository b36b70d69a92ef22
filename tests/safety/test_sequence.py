"""ampc.safety.sequence: the terminal set, the online check and the shifted-sequence fallback."""

import numpy as np
import pytest

from ampc.errors import AmpcError
from ampc.safety.sequence import (
    CHECKS, SafeSequencePolicy, SequenceSafetyConfig, admissible_level, check_sequences, invariant, safe_rollout,
    teacher_terminal_set, terminal_set,
)
from ampc.teacher import MPCConfig, MPCTeacher, lqr_gain


@pytest.fixture(scope="module")
def teacher(bicycle):
    return MPCTeacher.shared(bicycle, MPCConfig(sequence=True))


@pytest.fixture(scope="module")
def omega(teacher):
    return teacher_terminal_set(teacher)


def test_terminal_set_invariant_on_10000_samples(bicycle, teacher, omega):
    """10,000 states drawn in Omega (another seed than the construction's): one step of the
    clipped LQR law on the model stays in Omega; Omega lies in the box and the law is unclipped."""
    assert omega.samples == 20_000 and 0 < omega.level <= omega.admissible_level
    rng = np.random.default_rng(123)
    x = np.concatenate([omega.sample(5_000, rng), omega.sample(5_000, rng, boundary=True)])
    assert len(x) == 10_000 and omega.contains(x * (1 - 1e-9)).all()
    np.testing.assert_allclose(omega.value(x[5_000:]), omega.level, rtol=1e-9)  # on the boundary
    assert invariant(bicycle, omega, x).all()
    assert bicycle.in_box(x).all()
    u = -x @ omega.K.T
    assert np.all((u >= bicycle.u_low) & (u <= bicycle.u_high))
    # the level is the largest admissible: a state just beyond it breaks a box side or a control bound
    big = omega.sample(20_000, rng, boundary=True) * np.sqrt(1.02 * omega.admissible_level / omega.level)
    u_big = -big @ omega.K.T
    assert (~bicycle.in_box(big)).any() or np.any((u_big < bicycle.u_low) | (u_big > bicycle.u_high))


def test_terminal_set_shrinks_until_invariant(bicycle, teacher):
    """A weak terminal gain: the admissible level is not invariant, so c is shrunk until it is."""
    _, _, p = (np.asarray(w) for w in (teacher.q, teacher.r, teacher.P))
    weak = 0.2 * lqr_gain(teacher)
    cfg = SequenceSafetyConfig(invariance_samples=2_000, shrink=0.8)
    box = np.asarray(bicycle.state_box)
    c0 = admissible_level(p, weak, box, bicycle.u_low, bicycle.u_high)
    try:
        om = terminal_set(bicycle, p, weak, cfg)
    except AmpcError as exc:  # no level works at all for this gain: said so in one line
        assert "no terminal set" in str(exc)
        return
    assert om.shrinks > 0 and om.level < c0
    from ampc.safety.sequence import TerminalSet

    at_c0 = TerminalSet(**{**om.__dict__, "level": c0})
    x0 = at_c0.sample(2_000, np.random.default_rng(0), boundary=True)
    assert not invariant(bicycle, at_c0, x0).all()
    x = om.sample(5_000, np.random.default_rng(9))
    assert invariant(bicycle, om, x).all()


def test_config_errors():
    for kw, msg in (({"box_scale": 0}, "box_scale"), ({"invariance_samples": 0}, "invariance_samples"),
                    ({"shrink": 1.0}, "shrink"), ({"max_shrinks": -1}, "max_shrinks")):
        with pytest.raises(AmpcError, match=msg):
            SequenceSafetyConfig(**kw)


def test_mpc_sequences_pass_and_wrong_ones_fail_each_check(bicycle, teacher, omega):
    x = np.random.default_rng(2).uniform(bicycle.state_low, bicycle.state_high, (30, 4)) * 0.4
    seq = teacher.label(x).sequence
    assert seq.shape == (30, 20, 2)
    good = check_sequences(bicycle, omega, x, seq)
    assert good.accepted.all() and good.states.shape == (30, 21, 4)
    out_of_bounds = seq.copy()
    out_of_bounds[:, 5, 1] = bicycle.u_high[1] + 1
    drive_out = np.broadcast_to(bicycle.u_high, seq.shape).copy()  # full throttle and steering: leaves B
    nan = seq.copy()
    nan[:, 3, 0] = np.nan
    assert check_sequences(bicycle, omega, x, out_of_bounds).failed["controls"].all()
    assert check_sequences(bicycle, omega, x, nan).failed["controls"].all()
    assert check_sequences(bicycle, omega, x, drive_out).failed["states"].all()
    import dataclasses

    tiny = dataclasses.replace(omega, level=1e-8)  # the MPC's x_N is near the origin, not that near
    late = check_sequences(bicycle, tiny, x, seq)
    assert late.failed["terminal"].all() and not late.failed["states"].any() and not late.accepted.any()


class WrongNetwork:
    """The MPC's sequence on the first call, then one that drives out of the box (full controls)."""

    def __init__(self, teacher, plant):
        self.teacher, self.plant, self.calls = teacher, plant, 0

    def __call__(self, x):
        self.calls += 1
        if self.calls == 1:
            return self.teacher.label(x).sequence
        return np.broadcast_to(self.plant.u_high, (len(x), 20, self.plant.nu)).copy()


def test_wrong_network_is_caught_and_fallback_keeps_the_box(bicycle, teacher, omega):
    x0 = np.random.default_rng(3).uniform(bicycle.state_low, bicycle.state_high, (6, 4)) * 0.5
    safe = SafeSequencePolicy(predict=WrongNetwork(teacher, bicycle), plant=bicycle, terminal=omega)
    run = safe_rollout(safe, x0, 80)
    assert run.accepted[:, 0].all() and not run.accepted[:, 1:].any()  # only the MPC's first sequence passes
    assert run.fallback[:, 1:].all()
    c = safe.counters
    assert c["fallback"] == 6 * 79 and c["unverified"] == 0 and c["fallback_invalid"] == 0
    assert c["failed"]["states"] == 6 * 79 and set(c["failed"]) == set(CHECKS)
    assert bicycle.in_box(run.states).all()  # 1.0 x B at every step, by construction
    assert omega.contains(run.states[:, -1]).all()  # and the fallback's terminal controller holds Omega
    assert np.all((run.controls >= bicycle.u_low) & (run.controls <= bicycle.u_high))
    # the same network without the check leaves the box
    from ampc.sim import rollout

    wrong = WrongNetwork(teacher, bicycle)
    plain = rollout(lambda x: wrong(x)[:, 0], bicycle, x0, 80)
    assert not bicycle.in_box(plain.states).all()


def test_no_accepted_sequence_yet_is_unverified_and_counted(bicycle, omega):
    bad = lambda x: np.broadcast_to(bicycle.u_high, (len(x), 20, 2)).copy()  # noqa: E731
    safe = SafeSequencePolicy(predict=bad, plant=bicycle, terminal=omega)
    d = safe.decide(np.zeros((3, 4)))
    assert d.unverified.all() and not d.fallback.any() and not d.accepted.any()
    np.testing.assert_array_equal(d.controls, np.broadcast_to(bicycle.u_high, (3, 2)))
    assert safe.counters["unverified"] == 3
    with pytest.raises(AmpcError, match="reset"):
        safe.decide(np.zeros((2, 4)))
    safe.reset()
    assert safe.counters["steps"] == 0 and safe.decide(np.zeros((2, 4))).unverified.all()


def test_lqr_steps_terminal_set_is_larger_and_invariant(bicycle, omega):
    """``X_M`` (x_N reaches Omega within M steps of the clipped LQR law inside B): it holds Omega,
    holds box states outside Omega, lies in B, and one step of the law maps it into itself
    (10,000 states drawn uniformly in B, those in X_M checked)."""
    from ampc.safety.sequence import TerminalSet, terminal_reached

    x_m = TerminalSet(**{**omega.__dict__, "lqr_steps": 20})
    x = np.random.default_rng(5).uniform(bicycle.state_low, bicycle.state_high, (10_000, 4))
    in_omega, in_x0, in_xm = omega.contains(x), terminal_reached(bicycle, omega, x), terminal_reached(bicycle, x_m, x)
    np.testing.assert_array_equal(in_x0, in_omega & bicycle.in_box(x))  # M = 0 is Omega
    assert np.all(in_xm[in_x0]) and np.sum(in_xm & ~in_omega) > 100  # larger than Omega
    inside = x[in_xm]
    assert bicycle.in_box(inside).all()
    assert terminal_reached(bicycle, x_m, bicycle.step(inside, x_m.control(inside))).all()  # invariant
    far = 2.5 * np.asarray(bicycle.state_high)[None, :]
    assert not terminal_reached(bicycle, x_m, far).any()  # outside B: never


def test_lqr_steps_check_accepts_what_omega_refuses_and_the_fallback_keeps_the_box(bicycle, teacher, omega):
    """The MPC's sequences whose x_N misses Omega pass with M = 20 where the LQR law brings x_N
    in; the wrong network's fallback keeps B with X_M as the terminal set."""
    from ampc.safety.sequence import TerminalSet

    x_m = TerminalSet(**{**omega.__dict__, "lqr_steps": 20})
    x0 = np.random.default_rng(11).uniform(bicycle.state_low, bicycle.state_high, (40, 4))
    seq = teacher.label(x0).sequence
    plain, longer = check_sequences(bicycle, omega, x0, seq), check_sequences(bicycle, x_m, x0, seq)
    assert np.all(longer.accepted[plain.accepted]) and np.sum(longer.accepted & ~plain.accepted) > 0
    safe = SafeSequencePolicy(predict=WrongNetwork(teacher, bicycle), plant=bicycle, terminal=x_m)
    start = x0[longer.accepted][:6]
    run = safe_rollout(safe, start, 80)
    assert run.accepted[:, 0].all() and run.fallback[:, 1:].all() and safe.counters["fallback_invalid"] == 0
    assert bicycle.in_box(run.states).all()
    with pytest.raises(AmpcError, match="lqr_steps"):
        SequenceSafetyConfig(lqr_steps=-1)
    assert terminal_set(bicycle, omega.P, omega.K, SequenceSafetyConfig(invariance_samples=500,
                                                                         lqr_steps=7)).lqr_steps == 7


def test_terminal_set_for_the_violation_box_is_invariant_on_10000_samples(bicycle, teacher, omega):
    """``box_scale = 1.05`` (the box whose violations the goals count): Omega grows, lies in
    1.05 x B, and one step of the clipped LQR law keeps 10,000 fresh samples in it."""
    wide = teacher_terminal_set(teacher, SequenceSafetyConfig(box_scale=1.05))
    assert wide.level > omega.level
    rng = np.random.default_rng(321)
    x = np.concatenate([wide.sample(5_000, rng), wide.sample(5_000, rng, boundary=True)])
    assert invariant(bicycle, wide, x).all()
    assert bicycle.in_box(x, 1.05).all() and not bicycle.in_box(x).all()
