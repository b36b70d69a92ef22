"""Run a saved policy without PyTorch: NumPy or ONNX Runtime only.

``load(directory, backend="numpy"|"onnx")`` reads a policy folder written by
:func:`ampc.policy.save_policy` (``policy.json`` + ``policy.safetensors`` or ``policy.onnx``)
and returns an object with ``act(states) -> controls``, float64 in and out, the same
normalisation and saturation as the PyTorch policy.  This module imports neither torch nor
CasADi, so it is what a deployment needs.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np


class _Base:
    def __init__(self, sidecar: dict) -> None:
        spec = sidecar["spec"]
        self.spec = spec
        self.state_names = tuple(spec["state_names"])
        self.control_names = tuple(spec["control_names"])
        xbox = np.asarray(spec["state_box"], dtype=np.float64)
        ubox = np.asarray(spec["control_bounds"], dtype=np.float64)
        self.u_low, self.u_high = ubox[:, 0], ubox[:, 1]
        self._xc, self._xh = xbox.mean(axis=1), (xbox[:, 1] - xbox[:, 0]) / 2
        self._uc, self._uh = ubox.mean(axis=1), (ubox[:, 1] - ubox[:, 0]) / 2

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.act(states)


class NumpyPolicy(_Base):
    """The MLP evaluated with NumPy matrix products (float32 weights, as trained)."""

    def __init__(self, sidecar: dict, tensors: dict[str, np.ndarray]) -> None:
        super().__init__(sidecar)
        idx = sorted({int(k.split(".")[1]) for k in tensors if k.startswith("net.") and k.endswith(".weight")})
        self.layers = [(np.ascontiguousarray(tensors[f"net.{i}.weight"].T), tensors[f"net.{i}.bias"]) for i in idx]
        act = self.spec.get("activation", "relu")
        self._act = {"relu": lambda z: np.maximum(z, 0, out=z), "tanh": np.tanh,
                     "elu": lambda z: np.where(z > 0, z, np.expm1(np.minimum(z, 0)))}[act]

    def act(self, states: np.ndarray) -> np.ndarray:
        x = np.asarray(states, dtype=np.float64)
        single = x.ndim == 1
        z = ((np.atleast_2d(x) - self._xc) / self._xh).astype(np.float32)
        for i, (w, b) in enumerate(self.layers):
            z = z @ w + b
            if i < len(self.layers) - 1:
                z = self._act(z)
        u = np.clip(self._uc + z.astype(np.float64) * self._uh, self.u_low, self.u_high)
        return u[0] if single else u


class OnnxPolicy(_Base):
    """The exported ONNX graph (normalisation and saturation inside) in ONNX Runtime."""

    def __init__(self, sidecar: dict, path: Path, threads: int = 1) -> None:
        super().__init__(sidecar)
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def act(self, states: np.ndarray) -> np.ndarray:
        x = np.asarray(states, dtype=np.float64)
        single = x.ndim == 1
        out = self.session.run(["control"], {"state": np.atleast_2d(x).astype(np.float32)})[0]
        u = np.clip(out.astype(np.float64), self.u_low, self.u_high)
        return u[0] if single else u


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load(directory: str | Path, backend: str = "numpy", *, threads: int = 1) -> NumpyPolicy | OnnxPolicy:
    """Load a policy folder for inference with ``backend`` ``numpy`` or ``onnx``.

    The file's SHA-256 is checked against the sidecar; a mismatch is refused.
    """
    directory = Path(directory)
    sidecar_path = directory / "policy.json"
    if not sidecar_path.is_file():
        raise FileNotFoundError(f"no policy.json in {directory}")
    sidecar = json.loads(sidecar_path.read_text())
    if backend == "numpy":
        from safetensors.numpy import load_file

        path = directory / sidecar["weights"]["file"]
        if _sha256(path) != sidecar["weights"]["sha256"]:
            raise ValueError(f"{path} does not match the sha256 in {sidecar_path}")
        return NumpyPolicy(sidecar, load_file(str(path)))
    if backend == "onnx":
        path = directory / sidecar["onnx"]["file"]
        if _sha256(path) != sidecar["onnx"]["sha256"]:
            raise ValueError(f"{path} does not match the sha256 in {sidecar_path}")
        return OnnxPolicy(sidecar, path, threads=threads)
    raise ValueError(f"unknown backend {backend!r}: use numpy or onnx")


__all__ = ["NumpyPolicy", "OnnxPolicy", "load"]
