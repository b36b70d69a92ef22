"""The quadrotor's and the chain's configs: valid for ``ampc config show``, naming loadable factories."""

import importlib
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name, key, ref", [
    ("quadrotor", "plant", "examples.quadrotor:make_plant"),
    ("quadrotor-setpoint", "teacher", "examples.quadrotor:make_setpoint_teacher"),
    ("chain-mass", "plant", "examples.chain_mass:make_plant"),
])
def test_the_config_validates_and_names_its_factory(name, key, ref):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-m", "ampc", "config", "show", "--config",
                          str(ROOT / "configs" / "examples" / f"{name}.toml")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    shown = tomllib.loads(out.stdout)
    assert shown[key] == ref and shown["learner"] == "dagger"
    module, function = ref.split(":")
    assert callable(getattr(importlib.import_module(module), function))
    if name.startswith("quadrotor") and key == "plant":
        assert shown["mpc"]["solver"] == "ipopt" and shown["ocp"]["horizon"] == 25 and "horizon" not in shown["mpc"]
