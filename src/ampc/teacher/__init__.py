"""Teachers: the Teacher protocol, ampc's MPC on an OCP, a user's do-mpc MPC, any callable.

See :mod:`ampc.teacher.base` for the protocol and :mod:`ampc.teacher.mpc` for ampc's MPC.  The
names load on first use: :mod:`ampc.teacher.config` (the MPC's settings) needs no CasADi.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ampc.imports import lazy_exports

if TYPE_CHECKING:
    from ampc.teacher.base import (  # noqa: F401
        CallableTeacher, Labels, SharedTeacher, Teacher, TeacherError, cached_teacher, check_teacher, load_teacher,
        lqr_gain, quadratic_weights, stage_cost,
    )
    from ampc.teacher.config import GUESSES, SOLVERS, MPCConfig  # noqa: F401
    from ampc.teacher.do_mpc import DoMPCProblem, DoMPCTeacher, from_do_mpc  # noqa: F401
    from ampc.teacher.mpc import MPCTeacher, Solution, lqr  # noqa: F401

_HOMES = {
    **dict.fromkeys(("CallableTeacher", "Labels", "SharedTeacher", "Teacher", "cached_teacher", "check_teacher",
                     "load_teacher", "lqr_gain", "quadratic_weights", "stage_cost"), "base"),
    "TeacherError": "base",
    **dict.fromkeys(("GUESSES", "SOLVERS", "MPCConfig"), "config"),
    **dict.fromkeys(("DoMPCProblem", "DoMPCTeacher", "from_do_mpc"), "do_mpc"),
    **dict.fromkeys(("MPCTeacher", "Solution", "lqr"), "mpc"),
}

__all__ = sorted(_HOMES)
__getattr__, __dir__ = lazy_exports(__name__, _HOMES)
