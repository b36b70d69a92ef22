"""ampc.runtime.load: run directories as the CLI takes them, one-line errors, and no torch."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from ampc import runtime
from ampc.errors import DataError
from ampc.policy import Policy, save_policy


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, bicycle):
    """A run directory as ``ampc train`` leaves it: the policy in ``RUN/policy/``."""
    policy = Policy.from_plant(bicycle, hidden=(16, 16), seed=2, plant_ref="bicycle")
    run = tmp_path_factory.mktemp("run")
    save_policy(policy, run / "policy")
    (run / "config.toml").write_text("# a run's other files\n")
    return policy, run


@pytest.mark.parametrize("backend", ["numpy", "onnx"])
def test_a_run_directory_loads_like_its_policy_folder(run_dir, backend, bicycle):
    policy, run = run_dir
    states = np.random.default_rng(0).uniform(-1, 1, size=(100, 4)) * bicycle.state_high
    from_run = runtime.load(run, backend)
    np.testing.assert_allclose(from_run.act(states), runtime.load(run / "policy", backend).act(states), atol=0, rtol=0)
    np.testing.assert_allclose(from_run.act(states), policy.act(states), atol=1e-5, rtol=0)


def test_a_folder_without_a_policy_is_one_line(tmp_path):
    with pytest.raises(runtime.PolicyError, match="no policy at .*run directory") as info:
        runtime.load(tmp_path)
    assert isinstance(info.value, DataError) and isinstance(info.value, ValueError)
    with pytest.raises(runtime.PolicyError, match="unknown backend 'tflite'"):
        runtime.load(tmp_path, "tflite")


def test_the_runtime_loads_a_run_directory_without_torch_or_casadi(run_dir):
    _, run = run_dir
    code = ("import sys; sys.modules['torch'] = None; sys.modules['casadi'] = None\n"
            "from ampc import runtime\n"
            "from ampc.policy import PolicySpec, PolicyError\n"
            f"for backend in ('numpy', 'onnx'):\n"
            f"    p = runtime.load({str(run)!r}, backend)\n"
            "    print(p.act([0.1, 0.2, 0.3, 0.4]), p.state_units, p.plant_ref)\n"
            "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "bicycle" in proc.stdout
