"""A 12-state quadrotor (a Bitcraze Crazyflie 2.1) hovering, and flying to a commanded position.

States (in deviations from hover at the origin): position ``x, y, z`` (m, world frame, z up),
velocity ``vx, vy, vz`` (m/s, world frame), attitude ``roll, pitch, yaw`` (rad, Z-Y-X Euler
angles) and body rates ``p, q, r`` (rad/s).  Controls: the four rotor thrusts as relative
deviations ``df1..df4`` from the hover thrust, ``f_i = (m g / 4) (1 + df_i)``, so that the origin
with zero control is an equilibrium and the control bounds are the motors' own:
``-1 <= df_i <= 4 f_max / (m g) - 1 = 1.145`` (motor off to full thrust).  Fractions of the hover
thrust, not newtons: the controls are of order one, as the states are.

Physical data (cited; values rounded as used):

* mass ``m = 0.027 kg``, 92 x 92 mm motor-to-motor, max take-off weight 42 g: Bitcraze,
  *Crazyflie 2.1 datasheet* (https://www.bitcraze.io/products/crazyflie-2-1/);
* arm length ``l = 0.046 m`` (centre to motor axis), inertia ``Ixx = Iyy = 1.66e-5``,
  ``Izz = 2.93e-5 kg m^2`` and the rotor torque/thrust ratio ``kappa = 0.005964 m``:
  J. Foerster, *System identification of the Crazyflie 2.0 nano quadrocopter*, BSc thesis,
  ETH Zurich, 2015 (diagonal of its identified inertia matrix);
* maximum thrust per motor ``f_max = 0.142 N`` (14.5 g, ~58 g for the four): Bitcraze wiki,
  *misc:investigations:thrust* (the thrust stand measurement at full battery).  The
  thrust-to-weight ratio is then 2.15, and the hover thrust 0.066 N per motor uses 47% of it.

Training box and why: tilt ``|roll|, |pitch| <= 0.35 rad`` (20 deg) is the roll/pitch limit of
the Crazyflie firmware's PID position controller (``rLimit``/``pLimit`` in
``src/modules/src/position_controller_pid.c``), and its velocity limit ``1 m/s``
(``xyVelMax``/``zVelMax``) sets the velocity box; yaw within ``0.5 rad`` of the hover heading;
body rates ``|p|, |q| <= 3 rad/s``, ``|r| <= 1.5 rad/s`` (a hover-regulation envelope, well below
the BMI088 gyro's 2000 deg/s range); positions within 1 m of the hover point.

Weights ``Q = diag(10, 10, 10, 1, 1, 1, 1, 1, 1, 0.1, 0.1, 0.1)``, ``R = 0.5 I``: with ten times
less ``R`` (and 0.01 on the rates) IPOPT met its 200-iteration limit on 3 of 30 box states.

Two OCPs (the default OCP's defaults, diagonal weights from :func:`make_plant`):

* hover regulation, :func:`make_ocp` / :func:`make_teacher` (also ``--plant
  examples.quadrotor:make_plant`` with ``[ocp]`` and ``[mpc]`` of a config);
* a position setpoint ``p_ref = (x_ref, y_ref, z_ref)``, each in [-0.5, 0.5] m, as three OCP
  parameters and the policy's input (as ``examples/cartpole_setpoint.py``):
  :func:`make_setpoint_ocp` / :func:`make_setpoint_teacher`.

From the repository root::

    ampc collect --plant examples.quadrotor:make_plant --episodes 20 --steps 60 --out data/quad
    ampc dagger --config configs/examples/quadrotor.toml --out runs/quadrotor
    ampc dagger --config configs/examples/quadrotor-setpoint.toml --out runs/quadrotor-setpoint

``python -m examples.quadrotor`` times the teachers (build, labels) on random inside states.
"""

from __future__ import annotations

import math
from typing import Mapping

import casadi as ca

from ampc.ocp import OCP, Parameter
from ampc.plants import Plant
from ampc.teacher import MPCConfig, MPCTeacher

#: Crazyflie 2.1 data (see the module docstring for the sources).
CRAZYFLIE: dict[str, float] = {
    "m": 0.027,        # kg
    "g": 9.81,         # m/s^2
    "l": 0.046,        # m, centre to motor axis
    "Ixx": 1.66e-5,    # kg m^2
    "Iyy": 1.66e-5,
    "Izz": 2.93e-5,
    "kappa": 0.005964,  # m, rotor drag torque per unit thrust
    "f_max": 0.142,    # N, per motor
}

#: Roll/pitch limit of the firmware's position controller (20 deg) and its velocity limit.
TILT_MAX = math.radians(20.0)
VEL_MAX = 1.0

#: Horizon of the example's OCPs: 25 steps of 0.04 s = 1 s.
HORIZON = 25


def default_config() -> MPCConfig:
    """The example's MPC settings: IPOPT, not fatrop.  On this plant fatrop stops short of the full
    OCP's solution on most states (status 1 after ~20-50 iterations) and the polish step finishes
    them with IPOPT, which then costs ~3x IPOPT alone (measured in docs/tutorials/larger-systems.md)."""
    return MPCConfig(solver="ipopt")


#: The commanded position, each coordinate in [-0.5, 0.5] m.
P_REF = (Parameter("x_ref", -0.5, 0.5, "m"), Parameter("y_ref", -0.5, 0.5, "m"), Parameter("z_ref", -0.5, 0.5, "m"))


def hover_thrust(params: Mapping[str, float] = CRAZYFLIE) -> float:
    """Thrust of one motor in hover, ``m g / 4`` (N)."""
    return params["m"] * params["g"] / 4


def quadrotor_dynamics(x: ca.SX, u: ca.SX, p: Mapping[str, float]) -> ca.SX:
    """Rigid body with four rotors in X configuration, thrusts as deviations from hover.

    Rotors 1..4 (Crazyflie numbering: front right, back right, back left, front left) sit at
    ``l / sqrt(2) * (+-1, +-1)`` in the body frame (x forward, y left, z up); rotors 1 and 3 spin
    one way, 2 and 4 the other, so their drag torques ``kappa f_i`` give the yaw torque.
    """
    vel, eta, omega = x[3:6], x[6:9], x[9:12]
    phi, theta, psi = eta[0], eta[1], eta[2]
    f = hover_thrust(p) * (1 + u)
    a = p["l"] / math.sqrt(2.0)
    thrust = f[0] + f[1] + f[2] + f[3]
    tau = ca.vertcat(a * (-f[0] - f[1] + f[2] + f[3]),      # roll: left rotors up
                     a * (-f[0] + f[1] + f[2] - f[3]),      # pitch: back rotors up (nose down is +pitch)
                     p["kappa"] * (-f[0] + f[1] - f[2] + f[3]))
    cph, sph, cth, sth, cps, sps = ca.cos(phi), ca.sin(phi), ca.cos(theta), ca.sin(theta), ca.cos(psi), ca.sin(psi)
    # third column of R = Rz(psi) Ry(theta) Rx(phi): the body z axis in the world frame
    z_body = ca.vertcat(cps * sth * cph + sps * sph, sps * sth * cph - cps * sph, cth * cph)
    acc = z_body * thrust / p["m"] - ca.vertcat(0, 0, p["g"])
    # Euler rates from body rates (Z-Y-X)
    eta_dot = ca.vertcat(omega[0] + sph * sth / cth * omega[1] + cph * sth / cth * omega[2],
                         cph * omega[1] - sph * omega[2],
                         sph / cth * omega[1] + cph / cth * omega[2])
    inertia = ca.vertcat(p["Ixx"], p["Iyy"], p["Izz"])
    j_omega = inertia * omega
    omega_dot = (tau - ca.cross(omega, j_omega)) / inertia
    return ca.vertcat(vel, acc, eta_dot, omega_dot)


def make_plant() -> Plant:
    """The Crazyflie in deviations from hover at the origin (12 states, 4 rotor thrusts)."""
    params = dict(CRAZYFLIE)
    hover = hover_thrust(params)
    return Plant(
        name="quadrotor",
        state_names=("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r"),
        state_units=("m",) * 3 + ("m/s",) * 3 + ("rad",) * 3 + ("rad/s",) * 3,
        control_names=("df1", "df2", "df3", "df4"),
        control_units=("1",) * 4,
        state_box=[[-1.0, 1.0]] * 3 + [[-VEL_MAX, VEL_MAX]] * 3
        + [[-TILT_MAX, TILT_MAX]] * 2 + [[-0.5, 0.5]] + [[-3.0, 3.0]] * 2 + [[-1.5, 1.5]],
        control_bounds=[[-1.0, params["f_max"] / hover - 1.0]] * 4,
        dt=0.04,
        dynamics=quadrotor_dynamics,
        params=params,
        cost_q=(10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1),
        cost_r=(0.5,) * 4,
        description="Crazyflie 2.1 quadrotor in deviations from hover (12 states, 4 rotor thrusts)",
    )


def make_ocp(horizon: int = HORIZON) -> OCP:
    """the default OCP of hover regulation (the origin)."""
    return OCP(make_plant(), horizon=horizon)


def make_teacher(config: MPCConfig | None = None, *, horizon: int = HORIZON) -> MPCTeacher:
    """The MPC teacher of hover regulation, :func:`make_ocp`, solved as ``config`` says (default
    :func:`default_config`)."""
    return MPCTeacher(make_ocp(horizon), config or default_config())


def setpoint(p: ca.SX) -> ca.SX:
    """The target centre for ``p = p_ref``: hovering at rest, level, at heading 0, at ``p_ref``."""
    return ca.vertcat(p[0], p[1], p[2], *([0] * 9))


def make_setpoint_ocp(horizon: int = HORIZON) -> OCP:
    """The OCP of flying to ``p_ref`` (three parameters: the policy's input beside the state)."""
    return OCP(make_plant(), horizon=horizon, parameters=P_REF, target=setpoint)


def make_setpoint_teacher(config: MPCConfig | None = None, *, horizon: int = HORIZON) -> MPCTeacher:
    """The MPC teacher of :func:`make_setpoint_ocp`, solved as ``config`` says (default :func:`default_config`)."""
    return MPCTeacher(make_setpoint_ocp(horizon), config or default_config())


def main(samples: int = 50, seed: int = 0) -> dict:
    """Build time of both teachers and their label times on ``samples`` random inside states."""
    import time

    import numpy as np

    out = {}
    rng = np.random.default_rng(seed)
    for name, factory in (("hover", make_teacher), ("setpoint", make_setpoint_teacher)):
        begin = time.perf_counter()
        teacher = factory()
        teacher.wait_compiled()  # a cold cache: the build includes the compile
        build = time.perf_counter() - begin
        states = rng.uniform(teacher.plant.state_low, teacher.plant.state_high, (samples, teacher.plant.nx))
        params = rng.uniform(-0.5, 0.5, (samples, 3)) if teacher.ocp.n_params else None
        labels = teacher.label(states, params)
        t = np.asarray(labels.solve_time_s) * 1e3
        out[name] = {"build_s": round(build, 2), "success": float(np.mean(labels.success)),
                     "label_ms_median": round(float(np.median(t)), 2),
                     "label_ms_p95": round(float(np.percentile(t, 95)), 2)}
        print(name, out[name])
    return out


if __name__ == "__main__":
    main()
