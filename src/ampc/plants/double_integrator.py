"""Two decoupled double integrators: a linear plant whose unconstrained MPC equals LQR.

States (p1, v1, p2, v2), controls (a1, a2): p_i' = v_i, v_i' = a_i.  Because the dynamics are
linear and RK4 is exact for them up to rounding, the MPC with the Riccati terminal weight P and
inactive constraints must return exactly the discrete LQR law ``u = -K x``; the tests use this to
check the teacher.
"""

from __future__ import annotations

from typing import Mapping

import casadi as ca

from ampc.plants.base import Plant


def double_integrator_dynamics(x: ca.SX, u: ca.SX, p: Mapping[str, float]) -> ca.SX:
    """p1' = v1, v1' = a1, p2' = v2, v2' = a2."""
    return ca.vertcat(x[1], u[0], x[3], u[1])


def make_double_integrator(*, dt: float = 0.1) -> Plant:
    """Two double integrators in a box of +-2 (positions) and +-2 (speeds), |a| <= 10."""
    axes = {"state_names": ("p1", "v1", "p2", "v2"), "state_units": ("m", "m/s") * 2,
            "control_names": ("a1", "a2"), "control_units": ("m/s^2",) * 2}
    return Plant(name="double_integrator", **axes, state_box=[[-2.0, 2.0]] * 4, control_bounds=[[-10.0, 10.0]] * 2,
                 dt=dt, dynamics=double_integrator_dynamics, cost_q=(1.0, 0.1) * 2, cost_r=(0.01, 0.01),
                 description="two decoupled double integrators (linear; MPC = LQR when unconstrained)")
