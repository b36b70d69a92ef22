"""The multi-start teacher: the cheapest of K starts, and the choice nearest a reference within a
cost window (``ampc.teacher.multistart``)."""

import numpy as np
import pytest

from ampc.data import sample_initial_states
from ampc.teacher import MPCTeacher, TeacherError
from ampc.teacher.multistart import MultiStartConfig, MultiStartTeacher, reference_rollout
from ampc.teacher.optimality import OptimalityConfig, check_optimality


@pytest.fixture(scope="module")
def two_minima(bicycle):
    """Outside states, the teacher's labels and the optimality check with 3 starts (a few of the
    40 labels have a cheaper minimum from another start)."""
    teacher = MPCTeacher(bicycle)
    x = sample_initial_states(bicycle, 40, "outside", np.random.default_rng(3))
    labels = teacher.label(x)
    # the multi-start teacher's starts (the check's own begin with the held-state start)
    return teacher, x, labels, check_optimality(teacher, x, labels, OptimalityConfig(guesses=3, held_start=False))


def test_cheapest_keeps_the_lowest_cost_of_the_starts(two_minima):
    teacher, x, labels, opt = two_minima
    moved = opt.cost_excess > 1e-3
    assert moved.sum() >= 2  # the states this test is about
    out = MultiStartTeacher(teacher, MultiStartConfig(starts=3)).label(x)
    np.testing.assert_allclose(out.cost, opt.best_cost)
    np.testing.assert_allclose(out.controls, opt.best_control)
    # elsewhere the teacher's own minimum (another start may reach it a solver tolerance cheaper)
    np.testing.assert_allclose(out.controls[~moved], labels.controls[~moved], atol=1e-4)
    assert all("+start" in s for s in out.solver[moved])
    assert np.all(out.iterations >= labels.iterations) and np.all(out.iterations[moved] > labels.iterations[moved])


def test_nearest_takes_the_minimum_next_to_the_reference_within_the_window(two_minima):
    teacher, x, labels, opt = two_minima
    i = int(np.nanargmax(opt.cost_excess))
    gap = opt.cost_excess[i]
    assert gap > 0.1  # the teacher's own label is >10% costlier than the cheapest minimum found
    state, own = x[i : i + 1], labels.controls[i : i + 1]

    def reference(states, params=None):  # a controller that acts as the teacher's own label
        return np.repeat(own, len(states), axis=0)

    wide = MultiStartTeacher(teacher, MultiStartConfig(starts=4, selection="nearest", tolerance=2 * gap),
                             reference=reference).label(state)
    np.testing.assert_allclose(wide.controls, own, atol=1e-9)  # the costlier minimum, next to the reference
    narrow = MultiStartTeacher(teacher, MultiStartConfig(starts=4, selection="nearest", tolerance=gap / 10),
                               reference=reference).label(state)
    assert narrow.cost[0] <= opt.best_cost[i] * (1 + gap / 10) and narrow.cost[0] < labels.cost[i]
    assert np.linalg.norm(narrow.controls - own) > 1e-3
    # tolerance 0: the cheapest, as selection = "cheapest"
    zero = MultiStartTeacher(teacher, MultiStartConfig(starts=4, selection="nearest", tolerance=0.0),
                             reference=reference).label(state)
    assert zero.cost[0] <= opt.best_cost[i] + 1e-9


def test_reference_rollout_and_fingerprint(bicycle):
    teacher = MPCTeacher(bicycle)
    x = np.array([[0.5, 0.2, 0.1, -0.1], [1.0, -1.0, 0.0, 0.3]])
    gain = teacher.K
    seq = reference_rollout(bicycle, lambda s, p: -s @ gain.T, x, None, 5)
    assert seq.shape == (2, 5, bicycle.nu)
    np.testing.assert_allclose(seq[:, 0], np.clip(-x @ gain.T, bicycle.u_low, bicycle.u_high))
    a = MultiStartTeacher(teacher, MultiStartConfig(selection="nearest"), version="policy-a")
    b = MultiStartTeacher(teacher, MultiStartConfig(selection="nearest"), version="policy-b")
    assert len({a.fingerprint(), b.fingerprint(), teacher.fingerprint()}) == 3
    assert a.K is teacher.K and a.ocp is teacher.ocp  # the wrapped teacher's attributes


def test_bad_settings_are_refused(double_integrator):
    from ampc.teacher import CallableTeacher

    with pytest.raises(TeacherError, match="selection"):
        MultiStartConfig(selection="best")
    with pytest.raises(TeacherError, match="starts"):
        MultiStartConfig(starts=0)
    with pytest.raises(TeacherError, match="ampc's MPC teacher"):
        MultiStartTeacher(CallableTeacher(double_integrator, lambda s: np.zeros((len(s), 1))))


def test_sequences_follow_the_chosen_minimum(bicycle, two_minima):
    """A teacher that gives whole control sequences: each row's sequence is the chosen solution's."""
    from ampc.teacher import MPCConfig

    _, x, _, opt = two_minima
    teacher = MPCTeacher(bicycle, MPCConfig(sequence=True))
    moved = np.flatnonzero(opt.cost_excess > 1e-3)[:2]
    out = MultiStartTeacher(teacher, MultiStartConfig(starts=3)).label(x[moved])
    assert out.sequence is not None and out.sequence.shape == (len(moved), teacher.ocp.horizon, bicycle.nu)
    np.testing.assert_allclose(out.sequence[:, 0], out.controls)
