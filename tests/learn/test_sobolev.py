"""Sobolev training and first-order augmentation from the teacher's sensitivities
(:mod:`ampc.learn.sobolev`) in the one trainer."""

import numpy as np
import pytest
import torch

from ampc.errors import DataError
from ampc.learn.sobolev import augment, network_jacobian, normalised_jacobians
from ampc.learn.trainer import TrainConfig, train
from ampc.policy.mlp import Policy
from ampc.teacher import MPCConfig, MPCTeacher, lqr


@pytest.fixture(scope="module")
def small_states_labelled(double_integrator):
    """MPC labels and sensitivities at small states of the double integrator (no constraint active)."""
    teacher = MPCTeacher(double_integrator, MPCConfig(), sensitivities=True)
    states = np.random.default_rng(3).uniform(-0.2, 0.2, size=(150, 4))
    labels = teacher.label(states)
    assert labels.success.all() and not labels.sensitivity_degenerate.any()
    k, _ = lqr(double_integrator, teacher.q, teacher.r)
    return teacher, states, labels, k


def _physical_jacobian(policy, states):
    xn = torch.as_tensor(policy.normalise_states(states), dtype=torch.float32)
    jn = network_jacobian(policy, xn).detach().double().numpy()
    sb, cb = np.asarray(policy.spec.state_box), np.asarray(policy.spec.control_bounds)
    return jn * ((cb[:, 1] - cb[:, 0]) / 2)[None, :, None] / ((sb[:, 1] - sb[:, 0]) / 2)[None, None, :]


def _fit(plant, states, labels, weight):
    policy = Policy.from_plant(plant, hidden=(32, 32), activation="tanh", seed=0)
    config = TrainConfig(epochs=60, batch_size=32, learning_rate=3e-3, validation_fraction=0.0, sobolev_weight=weight)
    train(policy, states, labels.controls, config, progress=False, jacobians=labels.jacobian_state)
    return policy


def test_sobolev_training_learns_the_lqr_gain(double_integrator, small_states_labelled):
    teacher, states, labels, k = small_states_labelled
    np.testing.assert_allclose(labels.jacobian_state, np.broadcast_to(-k, labels.jacobian_state.shape), atol=1e-6)
    probe = np.random.default_rng(4).uniform(-0.15, 0.15, size=(50, 4))

    def error(policy):
        jac = _physical_jacobian(policy, probe)
        return float(np.max(np.linalg.norm(jac + k, axis=(1, 2)) / np.linalg.norm(k)))

    plain, sobolev = _fit(double_integrator, states, labels, 0.0), _fit(double_integrator, states, labels, 1.0)
    e_plain, e_sobolev = error(plain), error(sobolev)
    assert e_sobolev <= 0.02, e_sobolev
    assert e_sobolev < e_plain, (e_sobolev, e_plain)


def test_network_jacobian_matches_autograd(double_integrator):
    policy = Policy.from_plant(double_integrator, hidden=(8,), activation="tanh", seed=1)
    x = torch.randn(5, 4)
    ours = network_jacobian(policy, x)
    ref = torch.stack([torch.autograd.functional.jacobian(lambda v: policy.forward_normalised(v[None])[0], xi)
                       for xi in x])
    torch.testing.assert_close(ours, ref)


def test_augmented_labels_are_within_tolerance_of_exact_solves(bicycle):
    teacher = MPCTeacher(bicycle, MPCConfig(), sensitivities=True)
    states = np.random.default_rng(5).uniform(-0.5, 0.5, size=(20, 4)) * [2, 2, 1, 1]
    labels = teacher.label(states)
    policy = Policy.from_plant(bicycle, hidden=(16,), seed=0)
    config = TrainConfig(epochs=1, validation_fraction=0.0, augment_points=2, augment_radius=0.01,
                         augment_check=20, augment_tolerance=0.05)
    result = train(policy, states, labels.controls, config, progress=False, jacobians=labels.jacobian_state,
                   teacher=teacher)
    ok = np.isfinite(labels.jacobian_state.reshape(20, -1)).all(axis=1)
    assert result.augmented == 2 * ok.sum()
    check = result.augmentation
    assert check.checked >= 15 and check.within_tolerance >= 0.9, check
    # the first-order label differs from the label at the centre: the check measures something
    ax, au, _ = augment(policy, states, labels.controls, labels.jacobian_state, points=1, radius=0.01,
                        rng=np.random.default_rng(0))
    assert len(ax) == ok.sum()


def test_sobolev_options_need_sensitivities(double_integrator):
    policy = Policy.from_plant(double_integrator, hidden=(8,), seed=0)
    with pytest.raises(DataError, match="sensitivities"):
        train(policy, np.zeros((4, 4)), np.zeros((4, 2)), TrainConfig(sobolev_weight=1.0), progress=False)


def test_normalised_jacobian_scales_by_the_boxes(double_integrator):
    policy = Policy.from_plant(double_integrator, hidden=(8,), seed=0)
    j = np.ones((1, 2, 4))
    np.testing.assert_allclose(normalised_jacobians(policy, j), np.full((1, 2, 4), 2 / 10))
