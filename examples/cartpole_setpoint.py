"""The cart-pole of ``examples/`` moving its cart to a commanded position.

The OCP declares one parameter, ``pos_ref`` in [-0.5, 0.5] m, and the target ``r(p) = (pos_ref,
0, 0, 0)``: the default costs are quadratic around it, and the success criterion's target set moves with
it.  The policy takes ``(x, pos_ref)``; evaluated with ``[evaluation] setpoint_every = K`` the
setpoint jumps to a new value every K steps of an episode::

    ampc dagger --config configs/examples/cartpole-setpoint.toml --out runs/cartpole-setpoint

(from the repository root).  ``python -m examples.cartpole_setpoint`` measures the MPC alone on
scheduled episodes.
"""

from __future__ import annotations

import casadi as ca

from ampc.ocp import OCP, Parameter
from ampc.teacher import MPCConfig, MPCTeacher
from examples.pendulum_cart import make_plant

#: The commanded cart position.
POS_REF = Parameter("pos_ref", -0.5, 0.5, "m")


def setpoint(p: ca.SX) -> ca.SX:
    """The target centre for the parameters ``p``: the cart at ``pos_ref``, upright and at rest."""
    return ca.vertcat(p[0], 0, 0, 0)


def make_ocp(horizon: int = 30) -> OCP:
    """The default OCP of the cart-pole around the commanded position."""
    return OCP(make_plant(), horizon=horizon, parameters=(POS_REF,), target=setpoint)


def make_teacher(config: MPCConfig | None = None, *, horizon: int = 30) -> MPCTeacher:
    """The MPC teacher of :func:`make_ocp` (default horizon 30 steps = 1.5 s), solved as ``config`` says."""
    return MPCTeacher(make_ocp(horizon), config)


def main(episodes: int = 20, steps: int = 150, every: int = 50, seed: int = 0) -> dict:
    """The MPC's success on ``episodes`` scheduled inside episodes (a setpoint change every
    ``every`` steps), by the evaluator; printed and returned."""
    from ampc.evaluate import MPC, EvaluationConfig, evaluate

    cfg = EvaluationConfig(episodes_inside=episodes, episodes_outside=0, episodes_outside_parameters=0, steps=steps,
                           setpoint_every=every, seed=seed, workers=1, timing_samples=10, holdable_horizon=0)
    ev = evaluate(MPC, make_teacher(), cfg, reference_cache=False)
    out = {"episodes": episodes, "steps": steps, "setpoint_every": every,
           "mpc_success": ev["mpc"]["inside"]["success_rate"],
           "median_label_ms": ev["mpc"]["inside"]["solve_time_s"]["median"] * 1e3}
    print(out)
    return out


if __name__ == "__main__":
    main()
