"""The policy network: an MLP with normalisation and saturation built into ``forward``.

``forward(x)`` maps raw states ``(batch, nx)`` to controls ``(batch, nu)`` inside the control
bounds: ``x_n = (x - centre) / half_width`` with the state box, ``z = mlp(x_n)`` in normalised
control units, ``u = clip(u_centre + u_half * z, u_low, u_high)``.  Training fits ``z`` to the
normalised labels (see :meth:`Policy.forward_normalised`), so saturation never blocks gradients.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from ampc.plants.base import Plant
from ampc.policy.spec import PolicySpec

_ACTIVATION_MODULES = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


class Policy(nn.Module):
    """An MLP policy ``u = pi(x)`` for one plant, described by a :class:`PolicySpec`.

    :param spec: plant interface, normalisation boxes and architecture.
    """

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.spec = spec
        widths = (spec.nx, *spec.hidden, spec.nu)
        layers: list[nn.Module] = []
        for i, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:])):
            layers.append(nn.Linear(n_in, n_out))
            if i < len(widths) - 2:
                layers.append(_ACTIVATION_MODULES[spec.activation]())
        self.net = nn.Sequential(*layers)
        xbox = torch.tensor(spec.state_box, dtype=torch.float32)
        ubox = torch.tensor(spec.control_bounds, dtype=torch.float32)
        self.register_buffer("state_centre", xbox.mean(dim=1))
        self.register_buffer("state_half", (xbox[:, 1] - xbox[:, 0]) / 2)
        self.register_buffer("control_centre", ubox.mean(dim=1))
        self.register_buffer("control_half", (ubox[:, 1] - ubox[:, 0]) / 2)
        self.register_buffer("control_low", ubox[:, 0].clone())
        self.register_buffer("control_high", ubox[:, 1].clone())

    @classmethod
    def from_plant(
        cls,
        plant: Plant,
        hidden: Sequence[int] = (512, 512),
        activation: str = "relu",
        *,
        seed: int | None = 0,
        plant_ref: str | None = None,
    ) -> "Policy":
        """A freshly initialised policy for ``plant``.

        :param plant: the plant; its state box and control bounds fix the normalisation, its
            units are recorded in the spec.
        :param hidden: hidden-layer widths.
        :param activation: hidden-layer activation (``"relu"``, ``"tanh"`` or ``"elu"``).
        :param seed: seed of the weight initialisation (PyTorch's default Linear init), so that
            the same seed gives the same weights; ``None`` draws from torch's global generator.
        :param plant_ref: the plant's import path as ``ampc`` takes it (``"bicycle"``,
            ``"examples.pendulum_cart:make_plant"``), recorded in the spec; ``None``: not recorded.
        """
        spec = PolicySpec(
            plant=plant.name,
            state_names=plant.state_names,
            control_names=plant.control_names,
            state_box=plant.state_box.tolist(),
            control_bounds=plant.control_bounds.tolist(),
            hidden=tuple(hidden),
            activation=activation,
            plant_ref=plant_ref,
            state_units=tuple(plant.state_units),
            control_units=tuple(plant.control_units),
        )
        if seed is None:
            return cls(spec)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return cls(spec)

    # ------------------------------------------------------------------ normalisation helpers
    def normalise_states(self, x: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """``(x - centre) / half_width`` with the state box; NumPy in gives float64 NumPy out.

        :param x: states ``(..., nx)``.
        """
        return _scaled(x, self.spec.state_box, self.state_centre, self.state_half)

    def normalise_controls(self, u: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Controls in normalised units (the bounds map to -1 and +1); NumPy in, NumPy out.

        :param u: controls ``(..., nu)``.
        """
        return _scaled(u, self.spec.control_bounds, self.control_centre, self.control_half)

    def denormalise_controls(self, z: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Inverse of :meth:`normalise_controls` (no saturation).

        :param z: normalised controls ``(..., nu)``.
        """
        if isinstance(z, np.ndarray):
            box = np.asarray(self.spec.control_bounds)
            return box.mean(axis=1) + z * ((box[:, 1] - box[:, 0]) / 2)
        return self.control_centre + z * self.control_half

    # ------------------------------------------------------------------ evaluation
    def forward_normalised(self, x_normalised: torch.Tensor) -> torch.Tensor:
        """The bare MLP: normalised states in, unsaturated normalised controls out (for training).

        :param x_normalised: normalised states ``(batch, nx)``.
        """
        return self.net(x_normalised)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw states ``(batch, nx)`` to controls ``(batch, nu)`` saturated to the bounds.

        :param x: states in physical units, same dtype as the weights (float32 by default).
        """
        u = self.denormalise_controls(self.net(self.normalise_states(x)))
        return torch.minimum(torch.maximum(u, self.control_low), self.control_high)

    def act(self, states: np.ndarray) -> np.ndarray:
        """Controls for a batch of states, float64 in and out, within the control bounds.

        The network has no mode-dependent layers, so this neither switches to eval mode nor
        records gradients (inference mode): batch-1 calls cost little more than the arithmetic.

        :param states: ``(n, nx)`` (or one state ``(nx,)``, which gives ``(nu,)``).
        :raises DataError: when the last axis is not ``nx`` long.
        """
        batch, single = self.spec.state_batch(states)
        param = next(self.parameters())
        with torch.inference_mode():
            x = torch.as_tensor(batch, dtype=param.dtype, device=param.device)
            u = self(x).to("cpu", torch.float64).numpy()
        bounds = self._bounds64
        u = np.clip(u, bounds[:, 0], bounds[:, 1])
        return u[0] if single else u

    @property
    def _bounds64(self) -> np.ndarray:
        cached = self.__dict__.get("_bounds_cache")
        if cached is None:
            cached = self.__dict__["_bounds_cache"] = np.asarray(self.spec.control_bounds, dtype=np.float64)
        return cached

    def parameter_count(self) -> int:
        """Number of trainable weights."""
        return sum(p.numel() for p in self.parameters())


def _scaled(v, box, centre: torch.Tensor, half: torch.Tensor):
    """``(v - centre) / half`` of a box: from the box in NumPy for an array, the buffers for a tensor."""
    if isinstance(v, np.ndarray):
        box = np.asarray(box)
        return (v - box.mean(axis=1)) / ((box[:, 1] - box[:, 0]) / 2)
    return (v - centre) / half
