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
