"""Teachers: the Teacher protocol, ampc's MPC on an OCP, a user's do-mpc MPC, any callable.

See :mod:`ampc.teacher.base` for the protocol and :mod:`ampc.teacher.mpc` for ampc's MPC.
"""

from ampc.teacher.base import (
    CallableTeacher, Labels, SharedTeacher, Teacher, TeacherError, cached_teacher, check_teacher, load_teacher,
    lqr_gain, quadratic_weights, stage_cost,
)
from ampc.teacher.do_mpc import DoMPCProblem, DoMPCTeacher, from_do_mpc
from ampc.teacher.mpc import GUESSES, SOLVERS, MPCConfig, MPCTeacher, Solution, lqr

__all__ = ["GUESSES", "SOLVERS", "CallableTeacher", "DoMPCProblem", "DoMPCTeacher", "Labels", "MPCConfig", "MPCTeacher",
           "SharedTeacher", "Solution", "Teacher", "TeacherError", "cached_teacher", "check_teacher", "from_do_mpc",
           "load_teacher", "lqr", "lqr_gain", "quadratic_weights", "stage_cost"]
