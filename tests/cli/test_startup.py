"""The command line answers at once: `ampc --help`, `--version` and refused bad inputs import none
of the heavy libraries (the timings themselves are a benchmark, benchmarks/startup.py)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = str(Path(__file__).resolve().parents[2] / "src")
HEAVY = ("torch", "casadi", "matplotlib", "scipy", "onnxruntime", "do_mpc")


def _imported(args, cwd):
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "ampc", *args], cwd=cwd, capture_output=True,
                         text=True, timeout=300, env={**os.environ, "PYTHONPATH": SRC, "COLUMNS": "80"})
    loaded = {line.split("|")[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    return out, [m for m in HEAVY if m in loaded]


@pytest.mark.parametrize("args, code", [
    (["--help"], 0), (["--version"], 0), (["dagger", "--help"], 0), (["colect"], 2),
    (["dagger", "--config", "nowhere.toml", "--out", "r"], 2), (["collect", "--set", "oops", "--out", "d"], 2),
    (["train", "--config", "bad.toml", "--out", "r"], 2),
    (["train", "--config", "epochs.toml", "--out", "r"], 2), (["dagger", "--config", "epochs.toml", "--out", "r"], 2),
    (["dagger", "--set", "train.epochs=-1", "--out", "r"], 2),
])
def test_answers_without_heavy_imports(tmp_path, args, code):
    (tmp_path / "bad.toml").write_text("[dagger\niterations = 3\n")
    (tmp_path / "epochs.toml").write_text('learner = "dagger"\n[train]\nepochs = -1\nbatch_size = 64\n')
    out, heavy = _imported(args, tmp_path)
    assert out.returncode == code, out.stderr[-2000:]
    assert heavy == [], f"`ampc {' '.join(args)}` imported {heavy}"
    if code == 2 and args[0] != "colect":
        lines = [line for line in out.stderr.splitlines() if not line.startswith("import time:") and line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), lines
        if "epochs.toml" in args or "train.epochs=-1" in args:
            assert "[train]" in lines[0] and "epochs must be at least 1" in lines[0], lines


def test_a_bad_train_value_reads_the_same_after_the_heavy_imports(tmp_path):
    """The start-up check of [train] says what the experiment's reader says, and leaves to it what
    it does not check (an unknown key, a wrong type, a value --set mends)."""
    from ampc.errors import AmpcError
    from ampc.run.config import load_config
    from tests.inprocess import run_ampc

    for table, expected in [("epochs = -1", "epochs must be at least 1"), ("loss = 'l2'", "loss must be one of"),
                            ("epochs = '3'", "train.epochs:"), ("epoch = 3", "did you mean 'epochs'"),
                            ("validation_fraction = 2.0", "train.validation_fraction: unknown key")]:
        (tmp_path / "c.toml").write_text(f"[train]\n{table}\n")
        with pytest.raises(AmpcError) as full:
            load_config(tmp_path / "c.toml")
        rc, _, err = run_ampc("train", "--config", "c.toml", "--out", "r", cwd=tmp_path)
        assert rc == 2 and expected in err and expected in str(full.value), (table, err, full.value)
    (tmp_path / "c.toml").write_text("[train]\nepochs = -1\n")
    assert load_config(tmp_path / "c.toml", ["train.epochs=2"]).train.epochs == 2
    rc, _, err = run_ampc("train", "--config", "c.toml", "--set", "train.epochs=0", "--out", "r", cwd=tmp_path)
    assert rc == 2 and "c.toml with --set: [train] training config: epochs must be at least 1" in err, err


def test_help_is_not_cut_at_80_columns(tmp_path):
    out, _ = _imported(["--help"], tmp_path)
    commands = out.stdout.split("Commands:")[1]
    assert "..." not in commands and "…" not in out.stdout
    from ampc.learners import registry

    flat = " ".join(out.stdout.split())
    for spec in registry().values():
        if spec.rounds is not None:
            assert " ".join(spec.summary.split()) in flat  # whole, with its "[dagger]"-like table names
    out, _ = _imported(["collect", "--help"], tmp_path)
    assert "ampc.teacher.MPCTeacher" in out.stdout and "[data] episodes" in out.stdout


def test_the_catalogue_is_the_registry():
    """What `ampc --help` lists without importing the learners is what importing them gives."""
    from ampc.learners import catalogue, registry

    listed = {name: (e.command, e.summary, e.rounds) for name, e in catalogue().items()}
    assert listed == {name: (s.command, s.summary, s.rounds is not None) for name, s in registry().items()}


def test_other_libraries_noise_is_hidden_unless_verbose():
    code = "from ampc.cli import quiet_libraries\n{}import do_mpc\n"
    run = lambda c: subprocess.run([sys.executable, "-W", "default", "-c", c], capture_output=True, text=True,  # noqa: E731
                                   timeout=300, env={**os.environ, "PYTHONPATH": SRC})
    assert "opcua" in run(code.format("")).stderr  # do-mpc's own warning, as a user's import shows it
    assert "opcua" not in run(code.format("quiet_libraries()\n")).stderr


def test_an_error_with_brackets_prints_whole(tmp_path):
    """A message with [brackets] (a TOML table, a list) reaches the user as written, not as Rich markup."""
    from tests.inprocess import run_ampc

    (tmp_path / "c.toml").write_text("[dagger]\niterations = -1\n")
    rc, out, err = run_ampc("dagger", "--config", "c.toml", "--out", "r", cwd=tmp_path)
    assert rc == 2 and "[dagger]" in err, err
