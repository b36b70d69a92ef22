import subprocess
import sys
from pathlib import Path

import pytest

TINY = """
name = "{name}"
learner = "{learner}"
plant = "bicycle"
seed = 0

[data]
episodes = 12
steps = 60
chunk_episodes = 3
validation_fraction = 0.25

[perturb]
sigma = 0.1

[dagger]
d0_episodes = 12
iterations = {iterations}
episodes_per_iteration = 4
steps = 60
evaluate_every = 1

[policy]
hidden = [64, 64]

[train]
epochs = 30
batch_size = 64
learning_rate = 3e-3

[evaluation]
episodes_inside = 4
episodes_outside = 4
steps = 60
timing_samples = 10
"""


def _config_maker(folder: Path):
    def make(learner: str, *, iterations: int = 2, name: str | None = None) -> Path:
        path = folder / f"{name or learner}.toml"
        path.write_text(TINY.format(name=name or f"tiny-{learner}", learner=learner, iterations=iterations))
        return path

    return make


@pytest.fixture
def tiny_config(tmp_path):
    return _config_maker(tmp_path)


@pytest.fixture(scope="module")
def module_tiny_config(tmp_path_factory):
    """``tiny_config`` for a module fixture (a run that several tests of one module read)."""
    return _config_maker(tmp_path_factory.mktemp("configs"))


def run_cli(*args, timeout=600):
    proc = subprocess.run([sys.executable, "-m", "ampc.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


@pytest.fixture(scope="session")
def cli():
    return run_cli
