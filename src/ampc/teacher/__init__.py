"""The teacher: a nonlinear MPC whose first control labels a state."""

from ampc.teacher.mpc import GUESSES, SOLVERS, Labels, MPCConfig, MPCTeacher, Solution, lqr

__all__ = ["GUESSES", "SOLVERS", "Labels", "MPCConfig", "MPCTeacher", "Solution", "lqr"]
