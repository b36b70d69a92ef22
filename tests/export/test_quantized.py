"""Tests of the int8 / int16 C export: the C equals ampc.export.quantized's NumPy reference bit for bit.

The C is compiled with the system compiler warning-free and run on 10,000 states uniform in twice
the training box (so that the input clamp and the output saturation both act), plus zero, inf
and NaN states; its printed controls (``%.9g``, which reads back to the same float32) must equal
the reference's exactly.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ampc.errors import AmpcError, DataError
from ampc.export import C_FILES, export_policy
from ampc.export import _units as export_units
from ampc.export.manifest import read_manifest, read_vectors_csv
from ampc.export.quantized import (QuantizedLayer, _bound, from_manifest, quantize, quantize_multiplier,
                                   requantize)
from ampc.policy import Policy, save_policy, sha256_file
from tests.export.policies import random_policy, twice_the_box

CC = shutil.which("cc") or shutil.which("gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc) found: the C export tests compile the code")
STRICT = ["-O2", "-Wall", "-Wextra", "-Werror", "-std=c99", "-pedantic-errors"]


def _policy(plant, hidden=(512, 512), seed=3, gain=20.0):
    """A random-init policy; ``gain`` scales the output layer so that saturation is exercised."""
    return random_policy(plant, hidden=hidden, seed=seed, gain=gain)


def _states(policy, n=10_000, seed=1):
    states = twice_the_box(policy, n, seed)
    special = np.array([[0, 0, 0, 0], [np.inf, 0, 0, 0], [-np.inf, 1, -1, 0], [0, 0, np.nan, 0]])
    return np.vstack([states, special]).astype(np.float32)


def _export(policy, tmp_path, precision, name=None, **kwargs):
    save_policy(policy, tmp_path / "policy")
    folder = tmp_path / (name or precision)
    paths = export_policy(tmp_path / "policy", folder, format="c", precision=precision, **kwargs)
    assert [p.name for p in paths] == list(C_FILES)
    return folder


def _compile(folder):
    exe = folder / "policy_exe"
    proc = subprocess.run([CC, *STRICT, "-o", str(exe), str(folder / "main.c"), str(folder / "ampc_policy.c")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr  # warning-free, no -lm
    return exe


def _run(exe, states):
    text = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in states) + "\n"
    proc = subprocess.run([str(exe)], input=text, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return np.loadtxt(proc.stdout.splitlines(), ndmin=2, dtype=np.float64).astype(np.float32)


@needs_cc
@pytest.mark.parametrize("precision", ["int8", "int16"])
def test_c_equals_numpy_reference_bit_for_bit(tmp_path, bicycle, precision):
    policy = _policy(bicycle)  # 4-512-512-2: the int16 accumulators come close to 2^31
    folder = _export(policy, tmp_path, precision)
    source = (folder / "ampc_policy.c").read_text()
    for forbidden in ("math.h", "malloc", "double", "expf", "lrintf", "roundf"):
        assert forbidden not in source
    inner = [line for line in source.splitlines() if "acc +=" in line]
    assert inner and all("float" not in line for line in inner)  # the inner loops are integer only
    quantized = quantize(policy, precision)
    states = _states(policy)
    got, want = _run(_compile(folder), states), quantized.forward(states)
    assert got.shape == want.shape == (len(states), 2)
    assert np.array_equal(got, want, equal_nan=True)  # bit for bit (NaN state -> NaN controls)
    assert np.all(np.isnan(got[-1])) and not np.isnan(got[:-1]).any()
    low, high = np.asarray(policy.spec.control_bounds, dtype=np.float32).T
    saturated = (want[:-1] == low) | (want[:-1] == high)
    assert 0.05 < saturated.mean() < 0.95  # both the saturated and the linear range are compared
    # the quantized policy is close to the float one inside the calibrated range (1.5x the box)
    inside = np.all(np.abs(states[:-4] - np.asarray(policy.spec.state_box).mean(axis=1))
                    <= 1.5 * (np.asarray(policy.spec.state_box)[:, 1] - np.asarray(policy.spec.state_box)[:, 0]) / 2,
                    axis=1)
    with torch.no_grad():
        float_u = policy(torch.from_numpy(states[:-4][inside])).numpy()
    error = np.abs(want[:-4][inside] - float_u) / (high - low)
    assert error.max() < {"int8": 0.05, "int16": 0.005}[precision]
    assert all(layer.accumulator_bound < 2**31 for layer in quantized.layers)


@needs_cc
def test_program_refuses_a_mismatching_test_vector(tmp_path, bicycle):
    policy = _policy(bicycle, hidden=(32, 32))
    folder = _export(policy, tmp_path, "int8")
    exe = _compile(folder)
    ok = subprocess.run([str(exe)], input="0 0 0 0\n", capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and ok.stderr == "", ok.stderr
    header = folder / "test_vectors.h"
    text = header.read_text()
    start = text.index("ampc_test_controls")
    first = text.index("{", text.index("{", start) + 1) + 1
    end = text.index(",", first)
    value = float(text[first:end].rstrip("f"))
    header.write_text(text[:first] + f"{value + 0.001:.9g}f" + text[end:])  # one expected value off by 1e-3
    bad = subprocess.run([str(_compile(folder))], input="0 0 0 0\n", capture_output=True, text=True, timeout=60)
    assert bad.returncode == 3 and bad.stdout == ""
    assert "test vector 0" in bad.stderr and "1 of 32 test vectors do not match (precision int8)" in bad.stderr


def test_manifest_and_test_vectors_round_trip(tmp_path, bicycle):
    policy = _policy(bicycle, hidden=(32, 16))
    folder = _export(policy, tmp_path, "int16")
    manifest = read_manifest(folder)
    assert manifest["precision"] == "int16" and manifest["architecture"]["widths"] == [4, 32, 16, 2]
    assert manifest["architecture"]["state_units"] == list(bicycle.state_units)
    for name, digest in manifest["source"]["files_sha256"].items():
        assert digest == sha256_file(tmp_path / "policy" / name)
    assert set(manifest["source"]["files_sha256"]) == {"policy.safetensors", "policy.json", "policy.onnx"}
    for name, digest in manifest["files_sha256"].items():
        assert digest == sha256_file(folder / name), name
    assert set(manifest["files_sha256"]) == set(C_FILES) - {"manifest.json"}
    calibration = manifest["quantization"]["calibration"]
    assert calibration["source"].startswith("uniform samples over 1.5x the training box") and calibration["seed"] == 0
    assert manifest["normalisation"]["state_centre"] == policy.state_centre.tolist()
    rebuilt = from_manifest(policy, manifest)  # the manifest's scales rebuild the same integer policy
    states, controls = read_vectors_csv(folder / "test_vectors.csv", nx=4)
    assert states.shape == (32, 4) and controls.shape == (32, 2)
    assert np.array_equal(rebuilt.forward(states), controls)
    assert manifest["test_vectors"]["tolerance"] == [0.0, 0.0]
    header = (folder / "ampc_policy.h").read_text()
    assert "#define AMPC_PRECISION \"int16\"" in header and "int32 accumulation" in header
    with torch.no_grad():
        policy.net[0].weight.mul_(1.5)
    with pytest.raises(DataError, match="disagrees with this policy"):
        from_manifest(policy, manifest)
    float_manifest = read_manifest(_export(_policy(bicycle, hidden=(32, 16)), tmp_path, "float32"))
    assert float_manifest["quantization"] is None and float_manifest["test_vectors"]["tolerance_rule"].startswith("0.0001")
    # the export is deterministic: the same policy gives the same bytes
    again = _export(_policy(bicycle, hidden=(32, 16)), tmp_path, "int16", name="again")
    assert [(again / n).read_bytes() for n in C_FILES] == [(folder / n).read_bytes() for n in C_FILES]


def test_calibration_states_from_the_caller(tmp_path, bicycle):
    policy = _policy(bicycle, hidden=(32, 16))
    box = np.asarray(policy.spec.state_box)
    data = np.random.default_rng(4).uniform(box[:, 0], box[:, 1], size=(500, 4))
    folder = _export(policy, tmp_path, "int8", calibration=data)
    calibration = read_manifest(folder)["quantization"]["calibration"]
    assert calibration["source"] == "the caller's states" and calibration["count"] == 500
    assert len(calibration["sha256_float64"]) == 64
    narrow, wide = quantize(policy, "int8", data), quantize(policy, "int8")
    assert narrow.activation_ranges[0] < wide.activation_ranges[0]  # the box, not 1.5x the box
    with pytest.raises(DataError, match="calibration states must have shape"):
        quantize(policy, "int8", data[:, :3])
    with pytest.raises(DataError, match="NaN or inf"):
        quantize(policy, "int8", np.vstack([data, [[np.nan, 0, 0, 0]]]))


def test_accumulator_bound_is_sound_and_requantisation_is_fixed_point(rng):
    w = rng.integers(-127, 128, size=(6, 40))
    b = rng.integers(-1000, 1000, size=6)
    for signed, low in ((True, -255), (False, 0)):
        bound = _bound(w, b, 255, signed)
        # the extreme inputs: each a_j at the end of its range that pushes output i up (or down)
        worst = max(max(abs(int(b[i] + np.where(w[i] > 0, 255, low) @ w[i])),
                        abs(int(b[i] + np.where(w[i] < 0, 255, low) @ w[i]))) for i in range(6))
        assert worst == bound
    for real in (1e-6, 0.37, 0.5, 0.999999999, 1.0, 3.5):
        m0, shift = quantize_multiplier(real)
        assert 2**30 <= m0 < 2**31 and abs(m0 * 2.0**-shift - real) <= 2.0**-shift
    acc = np.array([-7, -1, 0, 1, 2, 3, 5, 1 << 20, 2**31 - 1], dtype=np.int64)
    m0, shift = quantize_multiplier(0.5)
    assert requantize(acc, m0, shift, 255).tolist() == [0, 0, 0, 1, 1, 2, 3, 255, 255]  # half up, ReLU, clamp
    with pytest.raises(AmpcError, match="out of the fixed-point range"):
        quantize_multiplier(1e-12)
    assert QuantizedLayer.__dataclass_params__.frozen


def test_units_from_the_sidecar_spec_and_bad_requests(tmp_path, bicycle):
    spec = SimpleNamespace(plant="nowhere", nx=2, nu=1, state_names=("a", "b"), control_names=("c",),
                           state_units=("m", "rad"), control_units=("N",))
    assert export_units(spec, None) == (("m", "rad"), ("N",))
    spec = SimpleNamespace(plant="nowhere", nx=2, nu=1, state_names=("a", "b"), control_names=("c",))
    assert export_units(spec, None) is None  # before the sidecar has units: '?' in the header
    policy = _policy(bicycle, hidden=(8,))
    save_policy(policy, tmp_path / "policy")
    with pytest.raises(AmpcError, match="unknown precision 'int4'"):
        export_policy(tmp_path / "policy", tmp_path / "x", format="c", precision="int4")
    with pytest.raises(AmpcError, match="ONNX export is float32 only"):
        export_policy(tmp_path / "policy", tmp_path / "x", format="onnx", precision="int8")
    tanh = Policy.from_plant(bicycle, hidden=(8,), activation="tanh")
    save_policy(tanh, tmp_path / "tanh")
    with pytest.raises(AmpcError, match="needs ReLU hidden layers"):
        export_policy(tmp_path / "tanh", tmp_path / "x", format="c", precision="int8")
    assert not (tmp_path / "x" / "ampc_policy.c").exists()
    assert json.loads((tmp_path / "policy" / "policy.json").read_text())["spec"]["hidden"] == [8]
    assert Path(tmp_path / "policy").is_dir()
