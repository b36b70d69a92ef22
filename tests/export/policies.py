"""What the export tests share: random-init policies and states in twice the training box."""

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


def twice_the_box(policy, n=10_000, seed=1):
    """``n`` states uniform in twice the policy's training box (float64)."""
    box = np.asarray(policy.spec.state_box)
    centre, half = box.mean(axis=1), (box[:, 1] - box[:, 0]) / 2
    return np.random.default_rng(seed).uniform(centre - 2 * half, centre + 2 * half, size=(n, len(centre)))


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
    box = np.asarray(policy.spec.parameter_ranges)
    centre, half = box.mean(axis=1), (box[:, 1] - box[:, 0]) / 2
    return np.random.default_rng(seed).uniform(centre - 2 * half, centre + 2 * half, size=(n, len(centre)))
