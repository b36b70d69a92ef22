"""What the export tests share: random-init policies, states in twice the training box, and
compiling and running the exported example program."""

import os
import shutil
import subprocess

import numpy as np
import torch

from ampc.policy import Policy


def random_policy(plant, hidden=(32, 16), activation="relu", seed=0, gain=1.0):
    """A random-init policy; ``gain`` scales the output layer so that saturation is exercised."""
    policy = Policy.from_plant(plant, hidden=hidden, activation=activation, seed=seed)
    with torch.no_grad():
        policy.net[-1].weight.mul_(gain)
        policy.net[-1].bias.mul_(gain)
    return policy


def _twice(box_, n, seed):
    """``n`` points uniform in twice the box ``(d, 2)`` around its centre (float64)."""
    box = np.asarray(box_)
    centre, half = box.mean(axis=1), (box[:, 1] - box[:, 0]) / 2
    return np.random.default_rng(seed).uniform(centre - 2 * half, centre + 2 * half, size=(n, len(centre)))


def twice_the_box(policy, n=10_000, seed=1):
    """``n`` states uniform in twice the policy's training box (float64)."""
    return _twice(policy.spec.state_box, n, seed)


#: The parameters of the parametric test policies: the bicycle's reference speed and wheelbase.
PARAMETERS = {"names": ("v_r", "L"), "units": ("m/s", "m"), "ranges": ((0.5, 1.5), (0.8, 1.2))}


def random_parametric_policy(plant, hidden=(32, 16), activation="relu", seed=0, gain=1.0, param_gain=4.0,
                             parameters=PARAMETERS):
    """A random-init policy taking ``(x, p)``; ``param_gain`` scales the first layer's parameter
    columns so that the parameters move the controls as much as the states do."""
    policy = Policy.from_plant(plant, hidden=hidden, activation=activation, seed=seed,
                               parameter_names=parameters["names"], parameter_units=parameters["units"],
                               parameter_ranges=parameters["ranges"])
    with torch.no_grad():
        policy.net[0].weight[:, policy.spec.nx:].mul_(param_gain)
        policy.net[-1].weight.mul_(gain)
        policy.net[-1].bias.mul_(gain)
    return policy


def params_twice_the_ranges(policy, n=10_000, seed=2):
    """``n`` parameter vectors uniform in twice the policy's parameter ranges (float64)."""
    return _twice(policy.spec.parameter_ranges, n, seed)


GCC = shutil.which("gcc")
#: Warning-free C99: the flags the example program must compile with.
STRICT = ["-O2", "-Wall", "-Wextra", "-Werror", "-std=c99", "-pedantic-errors"]


def compile_example(folder, flags=STRICT):
    """Compile the export's ``main.c`` with its ``ampc_policy.c`` (warning-free); the executable."""
    exe = folder / "policy_exe"
    proc = subprocess.run([GCC, *flags, "-o", str(exe), str(folder / "main.c"), str(folder / "ampc_policy.c"), "-lm"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr  # warning-free
    return exe


def run_example(exe, rows, check=True):
    """The controls the example program prints for ``rows`` (one input line each); with
    ``check=False`` the finished process, whatever its exit status."""
    text = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in rows) + "\n"
    proc = subprocess.run([str(exe)], input=text, capture_output=True, text=True, timeout=60)
    if not check:
        return proc
    assert proc.returncode == 0, proc.stderr
    return np.loadtxt(proc.stdout.splitlines(), ndmin=2)


MAKE = shutil.which("make")


def make(folder, *targets: str, timeout: int = 300) -> subprocess.CompletedProcess:
    """``make -C folder targets`` with the Makefile's own compiler and flags (``CC``, ``CFLAGS``
    and ``MAKEFLAGS`` of the test's environment removed), its output captured as text."""
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "CFLAGS", "MAKEFLAGS")}
    return subprocess.run([MAKE, "-C", str(folder), *targets], capture_output=True, text=True, env=env, timeout=timeout)
