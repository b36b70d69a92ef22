"""DAgger's rollout start regions."""

import numpy as np

from ampc.learners.dagger import rollout_starts
from ampc.plants import load_plant


def test_mixed_starts_are_half_inside_half_outside_and_seeded():
    plant = load_plant("bicycle")
    x0 = rollout_starts(plant, 41, "mixed", np.random.default_rng(3))
    inside = plant.in_box(x0)
    assert x0.shape == (41, plant.nx)
    assert inside[:21].all() and not inside[21:].any()
    assert plant.in_box(x0, 1.5).all()
    np.testing.assert_array_equal(x0, rollout_starts(plant, 41, "mixed", np.random.default_rng(3)))


def test_plain_regions_pass_through():
    plant = load_plant("bicycle")
    assert plant.in_box(rollout_starts(plant, 10, "inside", np.random.default_rng(0))).all()
    assert not plant.in_box(rollout_starts(plant, 10, "outside", np.random.default_rng(0))).any()
