"""Policies: the MLP that imitates the MPC, its spec, and its files (SPEC sections 4 and 6).

``Policy.from_plant(plant)`` builds a 4-512-512-2 ReLU network whose ``forward`` normalises the
states with the plant's box and saturates the controls to its bounds; ``save_policy`` /
``load_policy`` write and read ``policy.safetensors``, ``policy.json`` and ``policy.onnx``.
"""

from __future__ import annotations

from ampc.policy.io import export_onnx, load_policy, numpy_runtime, read_sidecar, save_policy, sha256_file
from ampc.policy.mlp import Policy
from ampc.policy.spec import ACTIVATIONS, PolicySpec

__all__ = [
    "ACTIVATIONS",
    "Policy",
    "PolicySpec",
    "export_onnx",
    "load_policy",
    "numpy_runtime",
    "read_sidecar",
    "save_policy",
    "sha256_file",
]
