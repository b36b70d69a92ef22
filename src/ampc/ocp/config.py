"""What the MPC of a plant optimises, as settings: :class:`OCPConfig`, the ``[ocp]`` table.

An experiment that names a plant (and no teacher of its own) builds the plant's OCP from these
settings: :meth:`OCPConfig.build`.  Every default is the :class:`ampc.ocp.OCP` field's own (read
from the dataclass, not written again), and how the OCP is solved is :class:`ampc.teacher.MPCConfig`'s.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from ampc.ocp import OCP, Parameter, check_scalars
from ampc.plants import Plant

_DEFAULT: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(OCP)}


@dataclass(frozen=True)
class OCPConfig:
    """The OCP of a plant's MPC: horizon, weights, the box's treatment and its penalty.

    :param horizon: prediction horizon N (control intervals).
    :param q: diagonal of the state weight Q (``nx`` entries); unset takes the plant's default.
    :param r: diagonal of the control weight R (``nu`` entries); unset takes the plant's default.
    :param state_bounds: the plant's state box on ``x_1..x_N``: ``soft`` (a penalty), ``hard``
        or ``none``.  The box is also the training box and the success envelope.
    :param slack_quadratic: weight of the squared violation of the soft state box.
    :param slack_linear: weight of the violation itself (an exact L1 penalty).
    """

    horizon: int = _DEFAULT["horizon"]
    q: tuple[float, ...] | None = _DEFAULT["Q"]
    r: tuple[float, ...] | None = _DEFAULT["R"]
    state_bounds: Literal["soft", "hard", "none"] = _DEFAULT["state_bounds"]
    slack_quadratic: float = _DEFAULT["slack_quadratic"]
    slack_linear: float = _DEFAULT["slack_linear"]

    def __post_init__(self) -> None:
        check_scalars(self.horizon, self.state_bounds, self.slack_quadratic, self.slack_linear)
        for name in ("q", "r"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, tuple(float(v) for v in value))

    def build(self, plant: Plant, parameters: tuple[Parameter, ...] = ()) -> OCP:
        """The OCP of ``plant`` with these settings (and the declared ``parameters``)."""
        return OCP(plant, horizon=self.horizon, Q=self.q, R=self.r, state_bounds=self.state_bounds,
                   slack_quadratic=self.slack_quadratic, slack_linear=self.slack_linear,
                   parameters=tuple(parameters))


__all__ = ["OCPConfig"]
