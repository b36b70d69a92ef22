"""``benchmarks/keep_out.py``'s count of episodes entering the keep-out disc, on trajectories
built by hand around the disc of ``examples/bicycle_obstacle.py``."""

import numpy as np


def test_entries_counts_episodes_that_enter_the_disc_after_their_start():
    from benchmarks.keep_out import entries
    from examples.bicycle_obstacle import CENTRE, RADIUS

    far = np.array([CENTRE[0] + 3 * RADIUS, 0.0, CENTRE[1], 0.0])
    centre = np.array([CENTRE[0], 0.0, CENTRE[1], 0.0])
    rim = np.array([CENTRE[0] + 0.999 * RADIUS, 0.0, CENTRE[1], 0.0])  # depth 8e-5: grazing, not an entry
    x = np.tile(far, (4, 6, 1))
    x[1, 3] = centre  # enters at step 3
    x[2, 0] = centre  # starts inside, leaves at once: not an entry
    x[3, 2] = rim
    got = entries(x)
    assert got["entered_disc"] == 1 and got["started_in_disc"] == 1
    assert np.isclose(got["deepest_entry"], RADIUS ** 2)
    x[1, 3] = far
    assert entries(x)["entered_disc"] == 0 and entries(x)["deepest_entry"] < 1e-3
