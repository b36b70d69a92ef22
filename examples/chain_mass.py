"""acados' chain of masses: ``n_mass`` balls linked by springs, the first fixed, the last one driven.

The benchmark of acados' ``examples/acados_python/chain_mass`` (after Kouzoupis et al., *Recent
advances in quadratic programming algorithms for nonlinear model predictive control*, 2018, and
https://github.com/dkouzoupis/hanging-chain-acado): ``n_mass`` point masses in 3-D, the first
fixed at the origin, neighbours linked by springs with the nonlinear force
``D (1 - L / |d|) d`` on a link ``d``, gravity on the ``M = n_mass - 2`` intermediate masses, and
the *velocity* of the last mass as the control.  Its state is acados' ``x = (positions of masses
1..M+1, velocities of masses 1..M)``: ``nx = 3 (M + 1) + 3 M = 6 n_mass - 9`` states (9, 15, 21, 27
for 3 to 6 masses) and ``nu = 3``.  acados' numbers: ``m = 0.033 kg`` per ball, ``D = 1 N/m``,
``L = 0.033 m``, ``Ts = 0.2 s``, ``|u_i| <= 1 m/s``, the wall ``y >= -0.05 m`` on every free mass
(soft, acados' ``Jsbx``), weights ``Q = 2 I`` (``2 (M + 1)`` on the last mass's position) and
``R = 0.02 I``.

Here the state is the deviation from acados' rest position ``x_rest`` (the last mass at
``(6 L (n_mass - 1), 0, 0)``, the others hanging in equilibrium, found by Newton's method once
per parameter set), so the origin with zero control is an equilibrium.  The wall
is the lower bound of the state box on the masses' ``y`` deviations (their rest ``y`` is 0), which
the MPC keeps as a *soft* bound on the predicted states ``x_1..x_N`` with the default OCP's
penalty, as acados does: the OCP stays in the default OCP's form (the fast teacher's presolve and
refine steps apply).  RK4 takes 2 sub-steps per 0.2 s interval (the fastest mode of the linearisation times the
sub-step: 0.76 for 3 masses to 1.03 for 6, inside RK4's stability region; acados integrates with a 2-stage IRK in 2 steps).

From the repository root (``n_mass = 4`` is the default plant; ``make_plant_3`` .. ``make_plant_6``
name each size)::

    ampc collect --plant examples.chain_mass:make_plant --episodes 10 --steps 40 --out data/chain
    ampc dagger --config configs/examples/chain-mass.toml --out runs/chain-mass

``python -m examples.chain_mass`` times the teacher per size.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Mapping

import casadi as ca
import numpy as np

from ampc.ocp import OCP
from ampc.plants import Plant
from ampc.teacher import MPCConfig, MPCTeacher

#: acados' chain parameters (examples/acados_python/chain_mass/utils.py, get_chain_params).
ACADOS: dict[str, float] = {"m": 0.033, "D": 1.0, "L": 0.033, "g": 9.81}
#: acados' wall: y >= Y_WALL on every free mass.
Y_WALL = -0.05
#: acados' sampling time and control bound.
TS, U_MAX = 0.2, 1.0
#: the example's horizon: 20 steps of 0.2 s = 4 s (acados: 40).
HORIZON = 20
SIZES = (3, 4, 5, 6)


def n_states(n_mass: int) -> int:
    """acados' state count ``(2 M + 1) * 3`` with ``M = n_mass - 2``."""
    return (2 * (n_mass - 2) + 1) * 3


def _absolute_dynamics(xa: ca.SX, u: ca.SX, n_mass: int, m: object, D: object, L: object, g: object) -> ca.SX:
    """acados' ``export_chain_mass_model``: ``xdot`` of the absolute state."""
    M = n_mass - 2
    pos, vel = xa[: 3 * (M + 1)], xa[3 * (M + 1):]
    force = [ca.vertcat(0, 0, -g) for _ in range(M)]
    for i in range(M + 1):
        d = pos[3 * i:3 * i + 3] - (pos[3 * i - 3:3 * i] if i > 0 else ca.DM.zeros(3))
        f = D / m * (1 - L / ca.norm_2(d)) * d
        if i < M:
            force[i] = force[i] - f
        if i > 0:
            force[i - 1] = force[i - 1] + f
    return ca.vertcat(vel, u, *force)


@lru_cache(maxsize=None)
def rest_position(n_mass: int, m: float = ACADOS["m"], D: float = ACADOS["D"], L: float = ACADOS["L"],
                  g: float = ACADOS["g"]) -> np.ndarray:
    """acados' ``compute_steady_state``: the chain at rest with the last mass at ``(6 L (n-1), 0, 0)``
    (Newton on the force balance from the straight line, to 1e-14)."""
    M = n_mass - 2
    end = np.array([6 * L * (n_mass - 1), 0.0, 0.0])
    nx = n_states(n_mass)
    inner = ca.SX.sym("p", 3 * M)  # the intermediate masses' positions (velocities 0)
    xa = ca.vertcat(inner, ca.DM(end), ca.DM.zeros(3 * M))
    residual = _absolute_dynamics(xa, ca.DM.zeros(3), n_mass, m, D, L, g)[3 * (M + 1):]
    solve = ca.rootfinder("rest", "newton", ca.Function("r", [inner], [residual]),
                          {"abstol": 1e-14, "max_iter": 100})
    line = np.linspace(0.0, end[0], n_mass)[1:-1]
    guess = np.column_stack([line, np.zeros(M), np.zeros(M)]).ravel()
    x = np.zeros(nx)
    x[: 3 * M] = np.asarray(solve(guess)).ravel()
    x[3 * M:3 * (M + 1)] = end
    return x


def chain_dynamics(x: ca.SX, u: ca.SX, p: Mapping[str, float]) -> ca.SX:
    """``xdot`` of the deviation ``x - x_rest`` (``p["n_mass"]`` masses; ``x_rest`` from
    :func:`rest_position` of the numeric ``m, D, L, g``)."""
    n_mass = int(p["n_mass"])
    rest = rest_position(n_mass, *(float(p[k]) for k in ("m", "D", "L", "g")))
    return _absolute_dynamics(x + ca.DM(rest), u, n_mass, p["m"], p["D"], p["L"], p["g"])


def make_plant(n_mass: int = 4) -> Plant:
    """The chain of ``n_mass`` masses (3 to 6: 9 to 27 states) in deviations from rest."""
    if n_mass not in SIZES:
        from ampc.plants import PlantError

        raise PlantError(f"chain_mass: n_mass must be one of {SIZES}, got {n_mass}")
    M = n_mass - 2
    pos_names = [f"{c}{i}" for i in range(1, M + 2) for c in "xyz"]
    vel_names = [f"v{c}{i}" for i in range(1, M + 1) for c in "xyz"]
    # deviations: +-0.1 m in x and z, y from the wall to +0.1 m, velocities +-0.5 m/s
    pos_box = [[-0.1, 0.1], [Y_WALL, 0.1], [-0.1, 0.1]] * (M + 1)
    q_pos = [2.0] * (3 * M) + [2.0 * (M + 1)] * 3
    return Plant(
        name=f"chain_mass_{n_mass}",
        state_names=tuple(pos_names + vel_names),
        state_units=("m",) * (3 * (M + 1)) + ("m/s",) * (3 * M),
        control_names=("ux", "uy", "uz"),
        control_units=("m/s",) * 3,
        state_box=pos_box + [[-0.5, 0.5]] * (3 * M),
        control_bounds=[[-U_MAX, U_MAX]] * 3,
        dt=TS,
        dynamics=chain_dynamics,
        params={**ACADOS, "n_mass": float(n_mass)},
        substeps=2,
        cost_q=tuple(q_pos + [2.0] * (3 * M)),
        cost_r=(0.02,) * 3,
        description=f"acados' chain of {n_mass} masses in deviations from rest ({n_states(n_mass)} states, "
                    "the last mass's velocity as control, a wall at y = -0.05 m)",
    )


def make_plant_3() -> Plant:
    return make_plant(3)


def make_plant_4() -> Plant:
    return make_plant(4)


def make_plant_5() -> Plant:
    return make_plant(5)


def make_plant_6() -> Plant:
    return make_plant(6)


def make_ocp(n_mass: int = 4, horizon: int = HORIZON) -> OCP:
    """the default OCP of the chain: back to rest, the wall as the soft state box's y bound."""
    return OCP(make_plant(n_mass), horizon=horizon)


def make_teacher(config: MPCConfig | None = None, n_mass: int = 4, *, horizon: int = HORIZON) -> MPCTeacher:
    """The MPC teacher of :func:`make_ocp` (default horizon 20 = 4 s), solved as ``config`` says.

    Without ``config``, 5 and 6 masses are interpreted (``jit=False``): compiling the fast path's
    functions of 6 masses ran three C compilers at 6-8 GB each for over 30 minutes on a 23 GB
    machine (one was killed for memory), see docs/tutorials/larger-systems.md."""
    config = config or MPCConfig(jit=False if n_mass >= 5 else None)
    return MPCTeacher(make_ocp(n_mass, horizon), config)


def make_teacher_3() -> MPCTeacher:
    return make_teacher(n_mass=3)


def make_teacher_6() -> MPCTeacher:
    return make_teacher(n_mass=6)


def wall_distance(plant: Plant, states: np.ndarray) -> np.ndarray:
    """``min_i y_i - Y_WALL`` over the free masses, per row of ``states`` (negative: through the wall)."""
    y = np.asarray(states)[..., [plant.state_names.index(f"y{i}") for i in range(1, int(plant.params["n_mass"]))]]
    return y.min(axis=-1) - Y_WALL


def main(samples: int = 30, seed: int = 0) -> dict:
    """Build and label times per size on ``samples`` random inside states."""
    import time

    out = {}
    rng = np.random.default_rng(seed)
    for n in SIZES:
        begin = time.perf_counter()
        teacher = make_teacher(n_mass=n)
        teacher.wait_compiled()  # a cold cache: the build includes the compile
        build = time.perf_counter() - begin
        states = rng.uniform(teacher.plant.state_low, teacher.plant.state_high, (samples, teacher.plant.nx))
        labels = teacher.label(states)
        t = np.asarray(labels.solve_time_s) * 1e3
        out[n] = {"nx": teacher.plant.nx, "build_s": round(build, 2), "success": float(np.mean(labels.success)),
                  "label_ms_median": round(float(np.median(t)), 2), "label_ms_p95": round(float(np.percentile(t, 95)), 2)}
        print(n, out[n])
    return out


if __name__ == "__main__":
    main()
