"""A plant defined outside ampc: an inverted pendulum on a cart, loaded by import path.

    ampc collect --plant examples.pendulum_cart:make_plant --episodes 20 --steps 100 --out data/cart

(run from the repository root, or put this module on PYTHONPATH).  Nothing in ampc changes:
a plant is data plus one symbolic dynamics function.
"""

from __future__ import annotations

from typing import Mapping

import casadi as ca

from ampc.plants import Plant


def cart_pendulum_dynamics(x: ca.SX, u: ca.SX, p: Mapping[str, float]) -> ca.SX:
    """States (position, speed, angle from upright, angular rate); control: force on the cart."""
    pos, vel, phi, omega = x[0], x[1], x[2], x[3]
    m, mc, l, g = p["m"], p["mc"], p["l"], p["g"]
    s, c = ca.sin(phi), ca.cos(phi)
    denom = mc + m * s**2
    acc = (u[0] + m * s * (l * omega**2 - g * c)) / denom
    alpha = (g * s - acc * c) / l
    return ca.vertcat(vel, acc, omega, alpha)


def make_plant() -> Plant:
    return Plant(
        name="cart_pendulum",
        state_names=("pos", "vel", "phi", "omega"),
        state_units=("m", "m/s", "rad", "rad/s"),
        control_names=("force",),
        control_units=("N",),
        state_box=[[-1.0, 1.0], [-1.0, 1.0], [-0.3, 0.3], [-1.0, 1.0]],
        control_bounds=[[-20.0, 20.0]],
        dt=0.05,
        dynamics=cart_pendulum_dynamics,
        params={"m": 0.2, "mc": 1.0, "l": 0.5, "g": 9.81},
        cost_q=(1.0, 0.1, 10.0, 0.1),
        cost_r=(0.01,),
        description="inverted pendulum on a cart (an example of a user-defined plant)",
    )
