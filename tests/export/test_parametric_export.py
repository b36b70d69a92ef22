"""Tests of the ONNX and C exports of a parametric policy ``u = pi(x, p)`` (issue 11).

As for the state-only exports (test_export.py), the C is compiled warning-free and run, with the
ONNX graph, on 10,000 ``(x, p)`` drawn uniformly in twice the training box and twice the
parameter ranges (inside and outside both); the controls must agree with PyTorch to 1e-4.  A
policy without parameters must export what the state-only code writes (the last tests).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

from ampc.export import C_FILES, export_policy
from ampc.export.manifest import read_vectors_csv
from ampc.export.templates import MAIN_C
from ampc.policy import Policy, save_policy
from tests.export.policies import (MAKE, make, GCC, PARAMETERS, params_twice_the_ranges, random_parametric_policy,
                                   random_policy, twice_the_box)
from tests.export.policies import compile_example as _compile
from tests.export.policies import run_example as _run

needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not found: the C export tests compile the generated code")
needs_make = pytest.mark.skipif(GCC is None or MAKE is None, reason="gcc or make not found")
TOL = 1e-4
SIGNATURE = "void ampc_policy(const float state[AMPC_NX], const float param[AMPC_NP], float control[AMPC_NU]);"
STATE_ONLY_SIGNATURE = "void ampc_policy(const float state[AMPC_NX], float control[AMPC_NU]);"


def _inputs(policy, n=10_000, seed=1):
    """``n`` states in twice the box and parameters in twice the ranges (float32); some rows
    inside both, most outside one of them."""
    x, p = twice_the_box(policy, n, seed), params_twice_the_ranges(policy, n, seed + 1)
    inside = []
    for values, box in ((x, policy.spec.state_box), (p, policy.spec.parameter_ranges)):
        box = np.asarray(box)
        inside.append(np.all(np.abs(values - box.mean(axis=1)) <= (box[:, 1] - box[:, 0]) / 2, axis=1))
    both = inside[0] & inside[1]
    if n >= 1000:  # about 1 row in 64 is inside both
        assert 0 < both.sum() and (~inside[0]).sum() > 0 and (inside[0] & ~inside[1]).sum() > 0
    return x.astype(np.float32), p.astype(np.float32)


def _torch(policy, x, p):
    with torch.no_grad():
        return policy(torch.from_numpy(x), torch.from_numpy(p)).numpy().astype(np.float64)


def _export(policy, tmp_path, format="c", name="out"):
    save_policy(policy, tmp_path / "policy")
    export_policy(tmp_path / "policy", tmp_path / name, format=format)
    return tmp_path / name


def test_onnx_matches_pytorch_on_x_and_p(tmp_path, bicycle):
    import onnxruntime as ort

    policy = random_parametric_policy(bicycle, gain=20.0)
    folder = _export(policy, tmp_path, "onnx")
    session = ort.InferenceSession(str(folder / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [(i.name, i.shape) for i in session.get_inputs()] == [("state", ["batch", 4]), ("param", ["batch", 2])]
    assert [o.name for o in session.get_outputs()] == ["control"]
    x, p = _inputs(policy)
    got = session.run(["control"], {"state": x, "param": p})[0]
    want = _torch(policy, x, p)
    assert got.shape == want.shape == (len(x), 2)
    assert np.max(np.abs(got - want)) <= TOL
    assert np.max(np.abs(want - _torch(policy, x, p[::-1].copy()))) > 0.1  # the parameters matter
    with pytest.raises(Exception, match="param"):  # the graph itself needs both inputs
        session.run(["control"], {"state": x})


def test_onnx_reexport_of_a_parametric_policy(tmp_path, bicycle):
    from ampc import runtime

    policy = random_parametric_policy(bicycle)
    save_policy(policy, tmp_path / "policy")
    (tmp_path / "policy" / "policy.onnx").unlink()
    export_policy(tmp_path / "policy", tmp_path / "out", format="onnx")
    x, p = _inputs(policy, n=200)
    np.testing.assert_allclose(runtime.load(tmp_path / "out", "onnx").act(x, p), _torch(policy, x, p),
                               atol=TOL, rtol=0)
    assert json.loads((tmp_path / "out" / "policy.json").read_text())["onnx"]["param_input"] == "param"


@needs_gcc
@pytest.mark.parametrize("activation, hidden", [("relu", (32, 16)), ("elu", (32, 16)), ("relu", (512, 512))])
def test_c_matches_pytorch_on_x_and_p(tmp_path, bicycle, activation, hidden):
    policy = random_parametric_policy(bicycle, hidden=hidden, activation=activation, gain=20.0)
    folder = _export(policy, tmp_path)
    x, p = _inputs(policy)
    got, want = _run(_compile(folder), np.hstack([x, p])), _torch(policy, x, p)
    assert got.shape == want.shape == (len(x), 2)
    assert np.max(np.abs(got - want)) <= TOL
    low, high = np.asarray(policy.spec.control_bounds).T
    saturated = np.isclose(want, low) | np.isclose(want, high)
    assert 0.05 < saturated.mean() < 0.95  # the gain makes the saturation matter
    nan = _run(_compile(folder), np.array([[0, 0, 0, 0, np.nan, 1.0]], dtype=np.float32))
    assert np.all(np.isnan(nan))  # a NaN parameter gives NaN controls


@needs_gcc
def test_c_header_documents_the_parameters(tmp_path, bicycle):
    policy = random_parametric_policy(bicycle)
    folder = _export(policy, tmp_path)
    header = (folder / "ampc_policy.h").read_text()
    assert SIGNATURE in header and STATE_ONLY_SIGNATURE not in header
    assert "#define AMPC_NX 4" in header and "#define AMPC_NP 2" in header and "#define AMPC_NU 2" in header
    assert "4+2-32-16-2" in header
    assert "cannot check its inputs" in header
    for name, unit, (lo, hi) in zip(PARAMETERS["names"], PARAMETERS["units"], PARAMETERS["ranges"]):
        assert re.search(rf"\] {re.escape(name)}\s+{re.escape(unit)}\s+training range \[{lo:g}, {hi:g}\]", header), name
    source = (folder / "ampc_policy.c").read_text()
    assert SIGNATURE.removesuffix(";") in source
    assert 'ampc_param_names[AMPC_NP] = {"v_r", "L"}' in source
    states, rest = read_vectors_csv(folder / "test_vectors.csv", policy.spec.nx + policy.spec.np)
    vectors = (folder / "test_vectors.csv").read_text().splitlines()[0].split(",")
    assert vectors == ["y", "v", "theta", "gamma", "v_r", "L", "u1", "u2"]
    np.testing.assert_allclose(rest, _torch(policy, states[:, :4].copy(), states[:, 4:].copy()), atol=1e-6, rtol=0)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["architecture"]["widths"] == [6, 32, 16, 2]
    assert manifest["architecture"]["parameter_names"] == ["v_r", "L"]
    again = export_policy(tmp_path / "policy", tmp_path / "again", format="c")  # deterministic
    assert [q.read_bytes() for q in again] == [(folder / n).read_bytes() for n in C_FILES]


@needs_make
def test_example_program_checks_its_input_count(tmp_path, bicycle):
    policy = random_parametric_policy(bicycle, hidden=(64, 64))
    folder = _export(policy, tmp_path)
    build = make(folder)
    assert build.returncode == 0 and "-Werror" in build.stdout, build.stderr
    exe = folder / "ampc_policy_example"
    x, p = _inputs(policy, n=50)
    np.testing.assert_allclose(_run(exe, np.hstack([x, p])), _torch(policy, x, p), atol=TOL, rtol=0)  # vectors pass
    for row, count in ((x[0], 4), (np.hstack([x[0], p[0], [1.0]]), 7), (np.hstack([x[0], p[0, :1]]), 5)):
        proc = _run(exe, [row], check=False)
        assert proc.returncode == 1 and proc.stdout == "", proc.stderr
        assert proc.stderr.strip() == (f"line 1: expected 6 numbers (4 state values, then 2 parameter values), "
                                       f"got {count}")
    assert "2 parameters" in subprocess.run([str(exe), "x"], capture_output=True, text=True, timeout=60).stderr
    bench = subprocess.run([str(exe), "--bench", "2000"], capture_output=True, text=True, timeout=60)
    assert bench.returncode == 0 and re.search(r"2000 calls, [0-9.]+ ns per call", bench.stdout), bench.stderr
    # a build that does not compute what was exported refuses to run (the vectors carry the parameters)
    source = folder / "ampc_policy.c"
    source.write_text(source.read_text().replace("static const float ampc_param_half[2] = {",
                                                 "static const float ampc_param_half[2] = {2.0f * "))
    assert make(folder).returncode == 0
    proc = _run(exe, np.hstack([x, p])[:1], check=False)
    assert proc.returncode == 3 and "test vectors do not match" in proc.stderr


def test_a_state_only_policy_exports_what_the_state_only_code_writes(tmp_path, bicycle):
    """The C signature, header, main.c, test vectors and ONNX inputs of a policy without parameters."""
    import onnxruntime as ort

    policy = random_policy(bicycle, hidden=(16, 8))
    folder = _export(policy, tmp_path, "c", "c")
    header = (folder / "ampc_policy.h").read_text()
    assert STATE_ONLY_SIGNATURE in header and "AMPC_NP" not in header and "param" not in header
    assert "4-16-8-2" in header
    source = (folder / "ampc_policy.c").read_text()
    assert "param" not in source and STATE_ONLY_SIGNATURE.removesuffix(";") in source
    assert (folder / "main.c").read_text() == MAIN_C
    assert "ampc_test_params" not in (folder / "test_vectors.h").read_text()
    assert (folder / "test_vectors.csv").read_text().splitlines()[0] == "y,v,theta,gamma,u1,u2"
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["architecture"]["widths"] == [4, 16, 8, 2] and "parameter_names" not in manifest["architecture"]
    session = ort.InferenceSession(str(tmp_path / "policy" / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["state"]
    assert set(policy.state_dict()) == set(Policy.from_plant(bicycle, hidden=(16, 8)).state_dict())


ARM = {name: shutil.which(name) for name in ("make", "arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")}


@pytest.mark.skipif(None in ARM.values(), reason="the Arm toolchain or qemu-system-arm not found (scripts/setup.sh)")
def test_bare_metal_build_passes_its_parametric_test_vectors_on_qemu(tmp_path, bicycle):
    folder = _export(random_parametric_policy(bicycle, hidden=(32, 32)), tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "CFLAGS", "MAKEFLAGS", "ARM_CFLAGS")}
    run = subprocess.run([ARM["make"], "-C", str(folder), "qemu", "QEMU_CALLS=3"], capture_output=True, text=True,
                         env=env, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "ampc test vectors: 32 of 32 pass (float32)" in run.stdout
    assert re.search(r"ampc_policy: \d+ instructions per call", run.stdout), run.stdout
