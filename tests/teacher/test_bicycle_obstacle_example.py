"""examples/bicycle_obstacle.py at a small size: its teacher keeps the closed loop out of the
disc that the plain MPC's closed loop crosses."""

import numpy as np

from ampc.teacher import MPCConfig, MPCTeacher
from examples import bicycle_obstacle


def test_the_obstacle_teacher_keeps_its_closed_loop_out_of_the_disc():
    teacher = bicycle_obstacle.make_teacher(MPCConfig(jit=False))
    assert isinstance(teacher, MPCTeacher) and teacher.plant.name == "bicycle"
    assert [(c.name, c.soft) for c in teacher.ocp.constraints] == [("obstacle", True)]
    result = bicycle_obstacle.main(episodes=6, steps=40, config=MPCConfig(jit=False))
    assert result["solve_success"] == 1.0
    assert result["entered_disc_without_constraint"] >= 2 / 6  # the disc is on their way
    assert result["entered_disc"] == 0.0 and result["deepest_entry"] <= 1e-6
    labels = teacher.label(np.array([[1.0, 0.0, -0.3, 0.0]]))
    assert labels.success.all()
