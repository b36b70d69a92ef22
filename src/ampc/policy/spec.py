"""The description of a policy that travels with its weights: :class:`PolicySpec`.

A spec holds everything needed to rebuild a :class:`~ampc.policy.mlp.Policy` before its weights
are loaded: the plant's name, state and control names, the training box and control bounds (which
fix the input/output normalisation and the output saturation), and the architecture.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any, Mapping

from ampc.errors import AmpcError, DataError

#: Hidden-layer activations a policy may use (the name is stored in the spec).
ACTIVATIONS: tuple[str, ...] = ("relu", "tanh", "elu")


def _pairs(value: Any, n: int, label: str) -> tuple[tuple[float, float], ...]:
    try:
        pairs = tuple((float(lo), float(hi)) for lo, hi in value)
    except (TypeError, ValueError):
        raise AmpcError(f"policy spec: {label} must be a list of [low, high] pairs") from None
    if len(pairs) != n:
        raise AmpcError(f"policy spec: {label} has {len(pairs)} rows, expected {n}")
    if not all(lo < hi for lo, hi in pairs):
        raise AmpcError(f"policy spec: every {label} row must have low < high")
    return pairs


@dataclass(frozen=True)
class PolicySpec:
    """Plant interface, normalisation and architecture of a policy network.

    :param plant: name of the plant the policy controls (e.g. ``"bicycle"``).
    :param state_names: one name per network input, in order.
    :param control_names: one name per network output, in order.
    :param state_box: ``nx`` pairs ``(low, high)``: the training box; inputs are normalised to
        ``(x - centre) / half_width`` with it.
    :param control_bounds: ``nu`` pairs ``(low, high)``: outputs are predicted in normalised
        units, mapped back with these bounds and saturated to them.
    :param hidden: widths of the hidden layers, e.g. ``(512, 512)``.
    :param activation: hidden-layer activation, one of :data:`ACTIVATIONS`.
    """

    plant: str
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    state_box: tuple[tuple[float, float], ...]
    control_bounds: tuple[tuple[float, float], ...]
    hidden: tuple[int, ...] = (512, 512)
    activation: str = "relu"

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        set_("state_names", tuple(str(s) for s in self.state_names))
        set_("control_names", tuple(str(s) for s in self.control_names))
        set_("state_box", _pairs(self.state_box, len(self.state_names), "state_box"))
        set_("control_bounds", _pairs(self.control_bounds, len(self.control_names), "control_bounds"))
        set_("hidden", tuple(int(h) for h in self.hidden))
        if not self.state_names or not self.control_names:
            raise AmpcError("policy spec: at least one state and one control are required")
        if any(h < 1 for h in self.hidden):
            raise AmpcError(f"policy spec: hidden layer widths must be positive, got {self.hidden}")
        if self.activation not in ACTIVATIONS:
            raise AmpcError(
                f"policy spec: unknown activation {self.activation!r}; use one of {', '.join(ACTIVATIONS)}"
            )

    @property
    def nx(self) -> int:
        """Number of inputs (states)."""
        return len(self.state_names)

    @property
    def nu(self) -> int:
        """Number of outputs (controls)."""
        return len(self.control_names)

    def to_dict(self) -> dict:
        """A JSON-ready dictionary (tuples become lists)."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PolicySpec":
        """Rebuild a spec from :meth:`to_dict` output.

        :param data: the dictionary; unknown keys are refused.
        :raises DataError: when keys are missing or unknown, or values are malformed.
        """
        if not isinstance(data, Mapping):
            raise DataError("policy spec must be a JSON object")
        fields = set(cls.__dataclass_fields__)
        missing, unknown = fields - set(data), set(data) - fields
        if missing or unknown:
            raise DataError(f"policy spec: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}")
        try:
            return cls(**data)
        except DataError:
            raise
        except (AmpcError, TypeError, ValueError) as exc:
            raise DataError(str(exc)) from None

    def to_json(self) -> str:
        """The spec as a JSON string."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "PolicySpec":
        """Rebuild a spec from :meth:`to_json` output.

        :param text: the JSON string.
        :raises DataError: on invalid JSON or a malformed spec.
        """
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataError(f"policy spec is not valid JSON: {exc}") from None
        return cls.from_dict(data)
