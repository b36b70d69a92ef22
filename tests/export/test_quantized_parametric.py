"""The int8 / int16 export of a parametric policy ``u = pi(x, p)`` (issue 11 with issue 13's quantization).

As for the state-only integer export (test_quantized.py), the C is compiled warning-free with gcc
and run on 10,000 ``(x, p)`` uniform in twice the training box and twice the parameter ranges
(so that the input clamp and the output saturation both act), plus NaN and inf rows; its printed
controls must equal the NumPy reference (:meth:`QuantizedPolicy.forward`) bit for bit, and the
reference must stay within the integer tests' error bound of the float PyTorch policy inside the
calibrated range (1.5x the box and the ranges).  A state-only policy's export keeps its
interface; a parametric one without its parameters is refused in one line (Python and the
example program), and ``ampc evaluate --precision`` feeds the quantized policy each episode's p.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pytest
import torch

import ampc.run.record
from ampc.errors import DataError
from ampc.evaluate.parameters import per_step
from ampc.export import C_FILES, export_policy
from ampc.export.manifest import read_manifest, read_vectors_csv, vector_params, vector_states
from ampc.export.quantized import from_manifest, quantize
from ampc.export.templates import MAIN_C
from ampc.policy import save_policy
from ampc.run.saved import evaluate_run, precision_policy
from tests.export.policies import (GCC, params_twice_the_ranges, random_parametric_policy, random_policy,
                                   twice_the_box)
from tests.export.policies import compile_example as _compile
from tests.inprocess import run_ampc
from tests.export.policies import run_example as _run

needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not found: the C export tests compile the generated code")
SIGNATURE = "void ampc_policy(const float state[AMPC_NX], const float param[AMPC_NP], float control[AMPC_NU])"
STATE_ONLY_SIGNATURE = "void ampc_policy(const float state[AMPC_NX], float control[AMPC_NU])"
#: The integer tests' bound on |quantized - float| inside the calibrated range, as a share of each control's range.
ERROR_BOUND = {"int8": 0.05, "int16": 0.005}


def _policy(plant, hidden=(64, 64), seed=3):
    """A random-init 4+2-64-64-2 policy; gain 20 on the output layer: its controls saturate often.

    Its parameter columns are PyTorch's init, as the state columns (``param_gain=1``): the
    weights of one layer share one scale, so parameter columns several times larger than the
    state columns would leave the states fewer levels (int8 max error 0.05 to 0.08 of the range
    with them 4x larger) than the state-only tests' bound allows."""
    return random_parametric_policy(plant, hidden=hidden, seed=seed, gain=20.0, param_gain=1.0)


def _inputs(policy, n=10_000):
    """``n`` states in twice the box and parameters in twice the ranges, then NaN / inf rows (float32)."""
    x, p = twice_the_box(policy, n, seed=1), params_twice_the_ranges(policy, n, seed=2)
    special_x = np.array([[0, 0, 0, 0], [np.inf, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, np.nan, 0],
                          [0, 0, 0, 0]])
    special_p = np.array([[1, 1], [1, 1], [np.inf, 1], [-np.inf, 0.9], [1, 1], [1, np.nan]])
    return np.vstack([x, special_x]).astype(np.float32), np.vstack([p, special_p]).astype(np.float32)


def _within(values, box_, scale):
    box = np.asarray(box_)
    return np.all(np.abs(values - box.mean(axis=1)) <= scale * (box[:, 1] - box[:, 0]) / 2, axis=1)


def _export(policy, tmp_path, precision, name=None):
    save_policy(policy, tmp_path / "policy")
    folder = tmp_path / (name or precision)
    paths = export_policy(tmp_path / "policy", folder, format="c", precision=precision)
    assert [p.name for p in paths] == list(C_FILES)
    return folder


@needs_gcc
@pytest.mark.parametrize("precision", ["int8", "int16"])
def test_c_equals_the_reference_and_the_reference_the_float_policy(tmp_path, bicycle, precision):
    policy = _policy(bicycle)
    folder = _export(policy, tmp_path, precision)
    source = (folder / "ampc_policy.c").read_text()
    assert SIGNATURE in source and "math.h" not in source and "double" not in source
    assert SIGNATURE + ";" in (folder / "ampc_policy.h").read_text()
    inner = [line for line in source.splitlines() if "acc +=" in line]
    assert inner and all("float" not in line for line in inner)  # the inner loops are integer only
    quantized = quantize(policy, precision)
    x, p = _inputs(policy)
    got = _run(_compile(folder), np.hstack([x, p])).astype(np.float32)
    want = quantized.forward(x, p)
    assert got.shape == want.shape == (len(x), 2)
    assert np.array_equal(got, want, equal_nan=True)  # bit for bit, NaN rows included
    nan_rows = np.isnan(x).any(axis=1) | np.isnan(p).any(axis=1)
    assert np.all(np.isnan(got[nan_rows])) and not np.isnan(got[~nan_rows]).any()
    low, high = np.asarray(policy.spec.control_bounds, dtype=np.float32).T
    regular = slice(0, len(x) - 6)
    saturated = (want[regular] == low) | (want[regular] == high)
    assert 0.05 < saturated.mean() < 0.95  # both the saturated and the linear range are compared
    # the parameters move the controls: the same states with other parameters give other controls
    assert np.abs(quantized.forward(x[regular], p[regular][::-1].copy()) - want[regular]).max() > 0.1 * (high - low).min()
    # inside the calibrated range (1.5x the box and 1.5x the ranges) the reference is close to PyTorch
    inside = _within(x[regular], policy.spec.state_box, 1.5) & _within(p[regular], policy.spec.parameter_ranges, 1.5)
    assert inside.sum() > 1000
    with torch.no_grad():
        float_u = policy(torch.from_numpy(x[regular][inside]), torch.from_numpy(p[regular][inside])).numpy()
    error = np.abs(want[regular][inside] - float_u) / (high - low)
    assert error.max() < ERROR_BOUND[precision]
    assert all(layer.accumulator_bound < 2**31 for layer in quantized.layers)
    # Python's act (float64, the evaluator's convention) is the same arithmetic
    assert np.array_equal(quantized.act(x[:50].astype(np.float64), p[:50].astype(np.float64)),
                          want[:50].astype(np.float64))


@pytest.fixture
def ampc_cli(tmp_path):
    """``ampc_cli(*args) -> (exit code, stdout, stderr)``: ``ampc`` in this process, in ``tmp_path``."""
    return lambda *args: run_ampc(*args, cwd=tmp_path)


@needs_gcc
def test_cli_int8_export_of_a_parametric_policy(tmp_path, bicycle, ampc_cli):
    policy = _policy(bicycle, hidden=(32, 16))
    save_policy(policy, tmp_path / "policy")
    rc, out, err = ampc_cli("export", "--policy", tmp_path / "policy", "--format", "c", "--out", tmp_path / "c8",
                            "--precision", "int8")
    assert rc == 0, err
    folder = tmp_path / "c8"
    assert all((folder / name).is_file() for name in C_FILES) and "ampc_policy.c" in out.replace("\n", "")  # Rich wraps paths
    header = (folder / "ampc_policy.h").read_text()
    assert "#define AMPC_NP 2" in header and '#define AMPC_PRECISION "int8"' in header
    assert "state and the" in header and "parameters are scaled" in header
    # the manifest: the parameters, their gains, and test vectors that carry the parameters
    manifest = read_manifest(folder)
    assert manifest["architecture"]["widths"] == [6, 32, 16, 2]
    assert manifest["architecture"]["parameter_names"] == ["v_r", "L"]
    quantized = quantize(policy, "int8")
    assert manifest["quantization"]["param_gain"] == [float(v) for v in quantized.param_gain]
    assert manifest["quantization"]["calibration"]["param_seed"] == quantized.calibration["param_seed"]
    inputs, controls = read_vectors_csv(folder / "test_vectors.csv", nx=6)
    spec = policy.spec
    assert (folder / "test_vectors.csv").read_text().splitlines()[0] == ",".join(
        [*spec.state_names, "v_r", "L", *spec.control_names])
    states, params = vector_states(policy.spec), vector_params(policy.spec)
    assert np.array_equal(inputs, np.hstack([states, params]))
    assert np.array_equal(controls, quantized.forward(states, params))
    assert "ampc_test_params" in (folder / "test_vectors.h").read_text()
    rebuilt = from_manifest(policy, manifest)  # the manifest's scales rebuild the same integer policy
    assert np.array_equal(rebuilt.forward(states, params), controls)
    # the example program checks its test vectors (with the parameters) and its input count
    exe = _compile(folder)
    assert np.array_equal(_run(exe, inputs).astype(np.float32), controls)
    short = _run(exe, states[:1], check=False)
    assert short.returncode == 1 and "expected 6 numbers (4 state values, then 2 parameter values), got 4" in short.stderr


def test_state_only_export_keeps_its_interface(tmp_path, bicycle):
    policy = random_policy(bicycle, hidden=(32, 16), seed=3, gain=20.0)
    for precision in ("int8", "int16"):
        folder = _export(policy, tmp_path, precision)
        source, header = (folder / "ampc_policy.c").read_text(), (folder / "ampc_policy.h").read_text()
        assert STATE_ONLY_SIGNATURE in source and STATE_ONLY_SIGNATURE + ";" in header
        for text in (source, header):
            assert "AMPC_NP" not in text and "param[" not in text and "ampc_param" not in text
        assert (folder / "main.c").read_text() == MAIN_C
        assert "ampc_test_params" not in (folder / "test_vectors.h").read_text()
        manifest = read_manifest(folder)
        assert "param_gain" not in manifest["quantization"]
        assert "params" not in manifest["quantization"]["calibration"]
        assert "parameter_names" not in manifest["architecture"]
        quantized = quantize(policy, precision)
        assert quantized.param_gain is None and quantized.param_centre is None
        states, controls = read_vectors_csv(folder / "test_vectors.csv", nx=4)
        assert np.array_equal(quantized.forward(states), controls)


def _one_line(exc_info, *words):
    text = str(exc_info.value)
    assert "\n" not in text, text
    for word in words:
        assert word in text, text


def test_missing_or_wrong_parameters_are_one_line(bicycle):
    policy = _policy(bicycle, hidden=(16,))
    quantized = quantize(policy, "int8")
    x = twice_the_box(policy, 5)
    with pytest.raises(DataError) as exc:
        quantized.act(x)
    _one_line(exc, "2 parameters", "v_r, L", "got none")
    with pytest.raises(DataError) as exc:
        quantized.forward(x)
    _one_line(exc, "v_r, L", "got none")
    with pytest.raises(DataError) as exc:
        quantized.act(x, np.ones((5, 1)))
    _one_line(exc, "(5, 2)", "(5, 1)")
    one = quantized.act(x, np.array([1.0, 1.0]))  # one parameter vector for every state
    assert np.array_equal(one, quantized.act(x, np.ones((5, 2))))
    state_only = quantize(random_policy(bicycle, hidden=(16,)), "int8")
    with pytest.raises(DataError) as exc:
        state_only.act(x, np.ones((5, 2)))
    _one_line(exc, "takes no parameters")
    with pytest.raises(DataError) as exc:  # the caller's calibration states need their parameters
        quantize(policy, "int8", x)
    _one_line(exc, "need their parameters", "v_r, L")
    with pytest.raises(DataError) as exc:
        quantize(policy, "int8", x, calibration_params=np.ones((4, 2)))
    _one_line(exc, "(5, 2)")


def test_caller_calibration_parameters_set_the_input_range(bicycle):
    policy = _policy(bicycle, hidden=(16,))
    box, ranges = np.asarray(policy.spec.state_box), np.asarray(policy.spec.parameter_ranges)
    rng = np.random.default_rng(4)
    x = rng.uniform(box[:, 0], box[:, 1], size=(300, 4))
    narrow = quantize(policy, "int8", x, calibration_params=rng.uniform(ranges[:, 0], ranges[:, 1], size=(300, 2)))
    wide = quantize(policy, "int8", x, calibration_params=rng.uniform(2 * ranges[:, 0] - ranges[:, 1],
                                                                      2 * ranges[:, 1] - ranges[:, 0], size=(300, 2)))
    assert narrow.activation_ranges[0] < wide.activation_ranges[0]  # |p_n| up to 1, against up to 3
    assert narrow.calibration["params"] == "the caller's parameters"
    assert len(narrow.calibration["params_sha256_float64"]) == 64


#: A bicycle run with the reference speed as a parameter: interpreted CasADi, few short episodes.
RUN_TOML = """
name = "quantized-vr"
learner = "bc"
plant = "bicycle"
seed = 0

[parameters]
v_r = [0.5, 1.5]

[ocp]
horizon = 10

[mpc]
jit = false
"""
SMALL = {"episodes_inside": 2, "episodes_outside": 1, "episodes_outside_parameters": 1, "steps": 12,
         "timing_samples": 2, "holdable_horizon": 0}


def test_evaluate_precision_feeds_the_quantized_policy_each_episodes_p(tmp_path, bicycle, monkeypatch):
    one = {"names": ("v_r",), "units": ("m/s",), "ranges": ((0.5, 1.5),)}
    policy = random_parametric_policy(bicycle, hidden=(16, 16), seed=4, gain=5.0, parameters=one)
    run = tmp_path / "run"
    save_policy(policy, run / "policy")
    (run / "config.toml").write_text(RUN_TOML)
    seen: list = []
    real = ampc.run.record.evaluate

    def evaluate(*args, **kwargs):
        seen.append(real(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(ampc.run.record, "evaluate", evaluate)
    metrics = evaluate_run(run, tmp_path / "ev-int8", evaluation=SMALL, workers=1, precision="int8")
    q = precision_policy(policy, "int8")
    bounds = np.asarray(policy.spec.control_bounds)
    ev = seen[0]
    assert set(ev.rollouts) == {"inside", "outside", "outside_parameters"}
    for region, runs in ev.rollouts.items():
        ro = runs["policy"]
        visited = ro.states[:, :-1].reshape(-1, policy.spec.nx)
        applied = ro.controls.reshape(-1, policy.spec.nu)
        p = per_step(ev.params[region], ro.steps)
        assert np.array_equal(applied, np.clip(q.act(visited, p), bounds[:, 0], bounds[:, 1]))  # bit for bit
        assert not np.array_equal(applied, np.clip(q.act(visited, p + 0.5), bounds[:, 0], bounds[:, 1]))
        assert np.isfinite(metrics["policy"][region]["success_rate"])
    assert metrics["policy_precision"]["precision"] == "int8"
    assert metrics["policy_precision"]["calibration"] == q.calibration
    saved = json.loads((tmp_path / "ev-int8" / "metrics.json").read_text())
    assert saved["policy_precision"]["calibration"]["params"].startswith("uniform samples over 1.5x")


@needs_gcc
def test_example_program_refuses_a_line_of_another_count_for_int16(tmp_path, bicycle):
    folder = _export(_policy(bicycle, hidden=(8,)), tmp_path, "int16")
    proc = subprocess.run([str(_compile(folder))], input="0 0 0 0 1 1 7\n", capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 1 and "got 7" in proc.stderr and proc.stdout == ""


ARM = {name: shutil.which(name) for name in ("make", "arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")}


@pytest.mark.skipif(None in ARM.values(), reason="the Arm toolchain or qemu-system-arm not found (scripts/setup.sh)")
@pytest.mark.parametrize("precision", ["int8", "int16"])
def test_m4_build_passes_its_parametric_test_vectors_on_qemu(tmp_path, bicycle, precision):
    """The M4's DSP path (SMLAD over blocks of four of the 4 + 2 inputs, then the rest) computes the reference."""
    folder = _export(_policy(bicycle, hidden=(16, 16)), tmp_path, precision)
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "CFLAGS", "MAKEFLAGS", "ARM_CFLAGS")}
    run = subprocess.run([ARM["make"], "-C", str(folder), "qemu", "QEMU_CALLS=3"], capture_output=True, text=True,
                         env=env, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"ampc test vectors: 32 of 32 pass ({precision})" in run.stdout


def test_cli_calibration_data_set_gives_each_state_its_parameters(tmp_path, bicycle, ampc_cli):
    from ampc.data import Dataset, labelled_table
    from ampc.ocp import Parameter
    from ampc.teacher import Labels

    policy = _policy(bicycle, hidden=(16,))  # parameters (v_r, L)
    save_policy(policy, tmp_path / "policy")
    rng = np.random.default_rng(5)
    n = 200
    x = twice_the_box(policy, n, seed=6) / 2
    stored = np.column_stack([rng.uniform(0.8, 1.2, n), rng.uniform(0.5, 1.5, n)])  # the data set's order: L, v_r
    labels = Labels(controls=np.zeros((n, 2)), status=np.array(["ok"] * n), iterations=np.ones(n, dtype=int),
                    solve_time_s=np.zeros(n), solver=np.array(["ipopt"] * n), cost=np.zeros(n),
                    success=np.ones(n, dtype=bool))
    for name, parameters in (("data", (Parameter("L", 0.8, 1.2, "m"), Parameter("v_r", 0.5, 1.5, "m/s"))),
                             ("data_vr", (Parameter("v_r", 0.5, 1.5, "m/s"),))):
        ds = Dataset.create(tmp_path / name, bicycle, parameters=parameters)
        params = stored if name == "data" else stored[:, 1:]
        ds.write_chunk("label-s00000000", labelled_table(bicycle, x, labels, source="label", seed=0, params=params,
                                                         parameter_names=[p.name for p in parameters]))
        ds.close()
    rc, _, err = ampc_cli("export", "--policy", tmp_path / "policy", "--format", "c", "--out", tmp_path / "c16",
                          "--precision", "int16", "--calibration", tmp_path / "data")
    assert rc == 0, err
    quantization = read_manifest(tmp_path / "c16")["quantization"]
    stored_x = Dataset.open(tmp_path / "data").arrays(successful_only=False)[0]
    want = quantize(policy, "int16", stored_x, calibration_params=stored[:, ::-1])  # in the policy's order
    assert quantization["activation_ranges"] == list(want.activation_ranges)
    assert quantization["calibration"] == json.loads(json.dumps(want.calibration))
    assert quantization["calibration"]["params"] == "the caller's parameters"
    assert want.activation_ranges != quantize(policy, "int16", stored_x, calibration_params=stored).activation_ranges
    # a data set without one of the policy's parameters: one line naming it, nothing written
    rc, _, err = ampc_cli("export", "--policy", tmp_path / "policy", "--format", "c", "--out", tmp_path / "bad",
                          "--precision", "int8", "--calibration", tmp_path / "data_vr")
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert rc != 0 and len(lines) == 1 and "Traceback" not in err and "['L']" in lines[0], err
    assert not (tmp_path / "bad").exists()
