"""Sobolev training and first-order augmentation from the teacher's sensitivities.

The trainer (:func:`ampc.learn.trainer.train`) takes, with the labels, their sensitivities
``J = du0*/dx0`` (``(n, nu, nx)``, from ``MPCTeacher(..., sensitivities=True)``; ``nan`` rows --
degenerate active sets -- are left out of the Jacobian term).  Both are used in the policy's
**normalised coordinates** (states ``(x - centre) / half_width`` of the state box, controls
mapped so that the bounds are -1 and +1), where the MSE term already lives::

    J_n = diag(1 / control_half) J diag(state_half)
    loss = mean_{batch, controls} (z - pi_n(x_n))^2
           + sobolev_weight * mean_{batch, entries} (J_n - d pi_n / d x_n)^2

so ``sobolev_weight = 1`` weighs an error of one normalised unit in one Jacobian entry like one in
one control.  The network's Jacobian is ``torch.func.jacrev`` of the MLP, ``vmap``-ed over the batch.

**Augmentation** (:func:`augment`): around each labelled state, ``augment_points`` more states
``x + d`` with ``d`` uniform in the ball of radius ``augment_radius`` (normalised units) and the
first-order label ``clip(u + J d)``; they carry the same Jacobian.  :func:`check_augmentation`
solves a sample of them exactly and reports how far the predicted labels are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def normalised_jacobians(policy, jacobians: np.ndarray) -> np.ndarray:
    """``J_n = diag(1 / control_half) J diag(state_half)`` for ``J`` of shape ``(n, nu, nx)``."""
    sb, cb = np.asarray(policy.spec.state_box, dtype=float), np.asarray(policy.spec.control_bounds, dtype=float)
    state_half, control_half = (sb[:, 1] - sb[:, 0]) / 2, (cb[:, 1] - cb[:, 0]) / 2
    return np.asarray(jacobians, dtype=float) * state_half[None, None, :] / control_half[None, :, None]


def network_jacobian(policy, x_normalised: torch.Tensor) -> torch.Tensor:
    """``d pi_n / d x_n`` of the bare MLP at each row, ``(batch, nu, nx)`` (differentiable in the
    weights: ``torch.func.jacrev`` of ``forward_normalised``, ``vmap``-ed over the batch)."""
    from torch.func import functional_call, jacrev, vmap

    module = _Normalised(policy)
    state = {**dict(module.named_parameters()), **dict(module.named_buffers())}

    def single(x: torch.Tensor) -> torch.Tensor:
        return functional_call(module, state, (x[None],))[0]

    return vmap(jacrev(single))(x_normalised)


class _Normalised(torch.nn.Module):
    """A module whose ``forward`` is the policy's ``forward_normalised`` (for ``functional_call``)."""

    def __init__(self, policy: torch.nn.Module) -> None:
        super().__init__()
        self.p = policy

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.p.forward_normalised(x)


def augment(policy, states: np.ndarray, controls: np.ndarray, jacobians: np.ndarray, *, points: int,
            radius: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-order augmented samples: ``points`` per row with a finite Jacobian, ``x + d`` with ``d``
    uniform in the ball of ``radius`` (normalised state units), label ``clip(u + J d)``.

    :returns: ``(states, controls, jacobians)`` of the new samples only (physical units).
    """
    ok = np.all(np.isfinite(jacobians.reshape(len(jacobians), -1)), axis=1)
    x, u, j = states[ok], controls[ok], jacobians[ok]
    nx = states.shape[1]
    if points < 1 or not len(x):
        return np.empty((0, nx)), np.empty((0, controls.shape[1])), np.empty((0,) + jacobians.shape[1:])
    sb, cb = np.asarray(policy.spec.state_box, dtype=float), np.asarray(policy.spec.control_bounds, dtype=float)
    half = (sb[:, 1] - sb[:, 0]) / 2
    direction = rng.standard_normal((len(x), points, nx))
    direction /= np.linalg.norm(direction, axis=2, keepdims=True)
    scale = radius * rng.uniform(size=(len(x), points, 1)) ** (1 / nx)  # uniform in the ball
    d = direction * scale * half  # physical units
    new_x = x[:, None, :] + d
    new_u = np.clip(u[:, None, :] + np.einsum("nij,npj->npi", j, d), cb[:, 0], cb[:, 1])
    new_j = np.repeat(j[:, None], points, axis=1)
    return new_x.reshape(-1, nx), new_u.reshape(-1, u.shape[1]), new_j.reshape((-1,) + jacobians.shape[1:])


@dataclass(frozen=True)
class AugmentationCheck:
    """Exact solves of a sample of augmented points.

    :ivar checked: how many points were solved (successful solves only).
    :ivar max_error: the largest ``|u_predicted - u_exact|`` (inf-norm, physical units).
    :ivar median_error: the median of the same.
    :ivar within_tolerance: the share of points within the tolerance.
    """

    checked: int
    max_error: float
    median_error: float
    within_tolerance: float


def check_augmentation(teacher, states: np.ndarray, controls: np.ndarray, *, samples: int, tolerance: float,
                       rng: np.random.Generator) -> AugmentationCheck:
    """Solve ``samples`` of the augmented ``states`` exactly and compare with ``controls``."""
    if samples < 1 or not len(states):
        return AugmentationCheck(0, float("nan"), float("nan"), float("nan"))
    pick = rng.choice(len(states), size=min(samples, len(states)), replace=False)
    labels = teacher.label(states[pick])
    err = np.abs(labels.controls - controls[pick]).max(axis=1)[labels.success]
    if not len(err):
        return AugmentationCheck(0, float("nan"), float("nan"), float("nan"))
    return AugmentationCheck(int(len(err)), float(err.max()), float(np.median(err)), float(np.mean(err <= tolerance)))
