"""Tests of ampc.export: the C and ONNX exports compute what the PyTorch policy computes.

The C tests compile the generated code warning-free (``-Wall -Wextra -Werror -std=c99``) and run
it on 10,000 states drawn uniformly in twice the training box (so inside and outside it); the
controls must agree with the PyTorch policy to 1e-4.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from ampc.errors import AmpcError, DataError
from ampc.export import C_FILES, export_policy, resolve_policy_dir
from ampc.policy import Policy, save_policy
from tests.export.policies import GCC, MAKE, make, random_policy, twice_the_box
from tests.export.policies import compile_example as _compile
from tests.export.policies import run_example as _run
from tests.inprocess import run_ampc

needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not found: the C export tests compile the generated code")
needs_make = pytest.mark.skipif(GCC is None or MAKE is None, reason="gcc or make not found: the Makefile test builds with both")
TOL = 1e-4


def _policy(plant, hidden=(32, 16), activation="relu", seed=0, gain=1.0):
    """A random-init policy; ``gain`` scales the output layer so that saturation is exercised."""
    return random_policy(plant, hidden=hidden, activation=activation, seed=seed, gain=gain)


def _states(policy, n=10_000, seed=1):
    """``n`` states uniform in twice the training box (float32), about 94% of them outside it."""
    states = twice_the_box(policy, n, seed)
    box = np.asarray(policy.spec.state_box)
    centre, half = box.mean(axis=1), (box[:, 1] - box[:, 0]) / 2
    inside = np.all(np.abs(states - centre) <= half, axis=1)
    assert 0 < inside.sum() < n  # both inside and outside the box
    return states.astype(np.float32)


def _torch(policy, states):
    with torch.no_grad():
        return policy(torch.from_numpy(states)).numpy().astype(np.float64)


def _export_c(policy, tmp_path, name="c"):
    save_policy(policy, tmp_path / "policy")
    paths = export_policy(tmp_path / "policy", tmp_path / name, format="c")
    assert [p.name for p in paths] == list(C_FILES)
    return tmp_path / name



@pytest.mark.parametrize("precision", ["float32", "int8"])
def test_c_header_documents_the_previous_control_inputs(tmp_path, bicycle, precision):
    """An input-rate policy's header says which inputs are the previous control to feed back; a
    policy without them gets no such note."""
    save_policy(_policy(bicycle.with_previous_control()), tmp_path / "prev")
    export_policy(tmp_path / "prev", tmp_path / "c", format="c", precision=precision)
    header = (tmp_path / "c" / "ampc_policy.h").read_text()
    assert "#define AMPC_NX 6" in header and "#define AMPC_NU 2" in header
    assert re.search(r"\[4\] u1_prev\s+m/s\^2\s+training box \[-10, 10\]", header)
    note = " ".join(line.lstrip(" *") for line in header.splitlines())
    assert "state[4..5] (u1_prev, u2_prev) are the previous control, not measurements" in note
    assert "pass the control[] the previous call returned (what was applied, within the bounds)" in note
    assert "before the first call, the values the actuators hold" in note
    assert note.index("u2_prev) are the previous control") < note.index("Output control[AMPC_NU]")
    save_policy(_policy(bicycle), tmp_path / "plain")
    export_policy(tmp_path / "plain", tmp_path / "plain_c", format="c", precision=precision)
    assert "previous control" not in (tmp_path / "plain_c" / "ampc_policy.h").read_text()

@needs_gcc
@pytest.mark.parametrize("activation", ["relu", "tanh", "elu"])
def test_c_matches_pytorch(tmp_path, bicycle, activation):
    policy = _policy(bicycle, activation=activation, gain=20.0)
    folder = _export_c(policy, tmp_path)
    source = (folder / "ampc_policy.c").read_text()
    assert ("#include <math.h>" in source) == (activation != "relu")  # libm only where needed
    for forbidden in ("malloc", "calloc", "free(", "stdio"):
        assert forbidden not in source
    states = _states(policy)
    got, want = _run(_compile(folder), states), _torch(policy, states)
    assert got.shape == want.shape == (len(states), 2)
    assert np.max(np.abs(got - want)) <= TOL
    low, high = np.asarray(policy.spec.control_bounds).T
    saturated = np.isclose(want, low) | np.isclose(want, high)
    assert 0.1 < saturated.mean() < 0.95  # the gain makes the saturation matter
    assert np.all(got >= low) and np.all(got <= high)


@needs_gcc
def test_c_full_size_policy_matches_and_header_documents_it(tmp_path, bicycle):
    policy = Policy.from_plant(bicycle, seed=3)  # 4-512-512-2 relu, the benchmarked size
    folder = _export_c(policy, tmp_path)
    states = _states(policy, seed=2)
    special = np.array([[0, 0, 0, 0], [np.nan, 0, 0, 0]], dtype=np.float32)
    got = _run(_compile(folder, ["-O2", "-Wall", "-Wextra", "-Werror", "-std=c99"]), np.vstack([states, special]))
    want = _torch(policy, np.vstack([states, special]))
    assert np.max(np.abs(got[:-1] - want[:-1])) <= TOL
    assert np.all(np.isnan(got[-1])) and np.all(np.isnan(want[-1]))  # a NaN state gives NaN controls
    header = (folder / "ampc_policy.h").read_text()
    sidecar = json.loads((tmp_path / "policy" / "policy.json").read_text())
    assert sidecar["weights"]["sha256"] in header
    assert "#define AMPC_NX 4" in header and "#define AMPC_NU 2" in header
    assert "void ampc_policy(const float state[AMPC_NX], float control[AMPC_NU]);" in header
    assert "4-512-512-2" in header
    for name, unit in zip((*bicycle.state_names, *bicycle.control_names), (*bicycle.state_units, *bicycle.control_units)):
        assert re.search(rf"\] {re.escape(name)}\s+{re.escape(unit)}\s", header), name
    # the export is deterministic: the same policy gives the same bytes
    again = export_policy(tmp_path / "policy", tmp_path / "again", format="c")
    assert [p.read_bytes() for p in again] == [(folder / n).read_bytes() for n in C_FILES]


@needs_make
def test_makefile_builds_example_stdin_and_bench(tmp_path, bicycle):
    policy = _policy(bicycle, hidden=(64, 64))
    folder = _export_c(policy, tmp_path)
    build = make(folder)
    assert build.returncode == 0, build.stderr
    assert "-Werror -std=c99" in build.stdout
    exe = folder / "ampc_policy_example"
    states = _states(policy, n=50)
    lines = "# a comment, then a blank line\n\n" + "\n".join(" ".join(map(str, row)) for row in states) + "\n"
    proc = subprocess.run([str(exe)], input=lines, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_allclose(np.loadtxt(proc.stdout.splitlines()), _torch(policy, states), atol=TOL, rtol=0)
    bad = subprocess.run([str(exe)], input="1 2 3\n", capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "line 1: expected 4 numbers" in bad.stderr
    bad = subprocess.run([str(exe)], input="1 2 x 4\n", capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "not a number" in bad.stderr
    assert subprocess.run([str(exe), "--bench", "0"], capture_output=True, timeout=60).returncode == 2
    # what it does when run by hand: --help, and from a terminal without input it says it reads stdin
    helped = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert helped.returncode == 0 and "test vectors match" in helped.stderr and "usage:" in helped.stderr
    assert _from_a_terminal(exe).count("reading from standard input, end with Ctrl-D") == 1
    quiet = subprocess.run([str(exe)], input="", capture_output=True, text=True, timeout=60)  # a pipe: silent
    assert quiet.returncode == 0 and quiet.stderr == ""
    bench = make(folder, "bench", "BENCH_N=2000")
    assert bench.returncode == 0, bench.stderr
    match = re.search(r"2000 calls, ([0-9.]+) ns per call", bench.stdout)
    assert match and float(match.group(1)) > 0, bench.stdout
    shared = make(folder, "shared")
    assert shared.returncode == 0 and (folder / "libampc_policy.so").is_file(), shared.stderr
    assert make(folder, "clean", timeout=60).returncode == 0
    assert sorted(p.name for p in folder.iterdir()) == sorted(C_FILES)


def _from_a_terminal(exe) -> str:
    """The stderr of ``exe`` run with a terminal as standard input, ended at once with Ctrl-D."""
    import os
    import pty

    master, slave = pty.openpty()
    proc = subprocess.Popen([str(exe)], stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    os.close(slave)
    os.write(master, b"\x04")
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        os.close(master)
    assert proc.returncode == 0, err
    return err


def test_onnx_export_matches_pytorch(tmp_path, bicycle):
    import onnxruntime as ort

    from ampc import runtime

    policy = _policy(bicycle, gain=20.0)
    save_policy(policy, tmp_path / "run" / "policy")
    paths = export_policy(tmp_path / "run", tmp_path / "onnx", format="onnx")  # a run directory resolves
    assert [p.name for p in paths] == ["policy.onnx", "policy.json"]
    session = ort.InferenceSession(str(paths[0]), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["state"] and [o.name for o in session.get_outputs()] == ["control"]
    states = _states(policy)
    got = session.run(["control"], {"state": states})[0]
    assert got.dtype == np.float32 and got.shape == (len(states), 2)
    assert np.max(np.abs(got - _torch(policy, states))) <= TOL
    loaded = runtime.load(tmp_path / "onnx", "onnx")  # the folder is a loadable policy (hash checked)
    np.testing.assert_allclose(loaded.act(states[:5]), _torch(policy, states[:5]), atol=TOL, rtol=0)


def test_onnx_export_reexports_missing_and_refuses_changed_onnx(tmp_path, bicycle):
    from ampc import runtime

    policy = _policy(bicycle)
    save_policy(policy, tmp_path / "policy")
    (tmp_path / "policy" / "policy.onnx").unlink()
    export_policy(tmp_path / "policy", tmp_path / "out", format="onnx")
    states = _states(policy, n=100)
    np.testing.assert_allclose(runtime.load(tmp_path / "out", "onnx").act(states), _torch(policy, states),
                               atol=TOL, rtol=0)
    (tmp_path / "policy" / "policy.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(DataError, match="does not match its sidecar"):
        export_policy(tmp_path / "policy", tmp_path / "out2", format="onnx")


def test_export_refuses_bad_input(tmp_path, bicycle):
    with pytest.raises(AmpcError, match="no policy at"):
        resolve_policy_dir(tmp_path)
    policy = _policy(bicycle)
    save_policy(policy, tmp_path / "policy")
    assert resolve_policy_dir(tmp_path) == tmp_path / "policy"
    with pytest.raises(AmpcError, match="unknown export format 'tflite'"):
        export_policy(tmp_path, tmp_path / "out", format="tflite")
    with pytest.raises(AmpcError, match="is the policy folder itself"):
        export_policy(tmp_path, tmp_path / "policy", format="onnx")
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(AmpcError, match="cannot write to"):
        export_policy(tmp_path, tmp_path / "a_file" / "out", format="c")
    weights = tmp_path / "policy" / "policy.safetensors"
    weights.write_bytes(weights.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(DataError, match="does not match its sidecar"):
        export_policy(tmp_path, tmp_path / "out", format="c")


def _one_line_error(capsys, monkeypatch, *args, pattern):
    """Run ``ampc export ARGS`` in this process: it must exit 2 with one ``error:`` line."""
    from ampc import cli

    monkeypatch.setattr(sys, "argv", ["ampc", "export", *map(str, args)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert exit_info.value.code == 2 and "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("error:") and pattern in lines[0], err


def test_cli_export(tmp_path, bicycle, capsys, monkeypatch):
    save_policy(_policy(bicycle), tmp_path / "run" / "policy")
    rc, stdout, stderr = run_ampc("export", "--policy", tmp_path / "run", "--format", "c", "--out", tmp_path / "c")
    assert rc == 0, stderr
    for name in C_FILES:
        assert f"wrote {tmp_path / 'c' / name}" in stdout.replace("\n", "")
    _one_line_error(capsys, monkeypatch, "--policy", tmp_path / "nowhere", "--format", "c", "--out", tmp_path / "x",
                    pattern="no policy at")
    _one_line_error(capsys, monkeypatch, "--policy", tmp_path / "run", "--format", "tflite", "--out", tmp_path / "x",
                    pattern="unknown export format")
    (tmp_path / "a_file").write_text("x")
    _one_line_error(capsys, monkeypatch, "--policy", tmp_path / "run", "--format", "onnx",
                    "--out", tmp_path / "a_file" / "x", pattern="cannot write to")
