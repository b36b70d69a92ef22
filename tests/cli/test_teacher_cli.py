"""A user's teacher by import path (``--teacher module:function``) through every learner of the CLI,
and the one-line errors of a teacher that cannot be used (issue "Your MPC as the teacher")."""

import json
import subprocess
import sys
import textwrap

import pytest

from ampc.learners import registry
from tests.inprocess import run_ampc

TEACHER_MODULE = textwrap.dedent('''
    """A teacher of one's own: the clipped LQR law of the double integrator, as a plain function."""
    import numpy as np

    from ampc.ocp import OCP
    from ampc.plants import make_double_integrator
    from ampc.teacher import CallableTeacher

    PLANT = make_double_integrator()
    GAIN = OCP(PLANT).lqr_gain


    def lqr_law(states):
        return np.clip(-np.asarray(states) @ GAIN.T, PLANT.u_low, PLANT.u_high)


    def make_teacher():
        return CallableTeacher(PLANT, lqr_law, name="lqr")


    def raises():
        raise RuntimeError("the license server is down")


    def not_a_teacher():
        return 42


    def lambda_teacher():
        return CallableTeacher(PLANT, lambda x: np.zeros((len(x), 2)))


    def bad_shape():
        return CallableTeacher(PLANT, lambda_free_bad)


    def lambda_free_bad(states):
        return np.zeros((len(states), 3))


    def bad_cost():
        from ampc.teacher import MPCTeacher

        return MPCTeacher(OCP(PLANT, stage_cost=lambda x, u, p: "x squared"))


    def bad_weights():
        from ampc.teacher import MPCTeacher

        return MPCTeacher(OCP(PLANT, Q=[1.0, 2.0, 3.0]))
''')

CONFIG = textwrap.dedent('''
    name = "tiny-{learner}"
    learner = "{learner}"
    teacher = "myteacher:make_teacher"
    seed = 0

    [data]
    episodes = 8
    steps = 30
    chunk_episodes = 4

    [dagger]
    d0_episodes = 8
    iterations = 1
    episodes_per_iteration = 4
    steps = 30
    evaluate_every = 1

    [falsify]
    d0_episodes = 8
    rounds = 1
    budget = 16
    top_k = 4
    steps = 30
    max_counterexamples = 2

    [policy]
    hidden = [16, 16]

    [train]
    epochs = 3
    batch_size = 64

    [evaluation]
    episodes_inside = 3
    episodes_outside = 3
    steps = 30
    timing_samples = 3
    holdable_horizon = 0
''')


def ampc(*args, cwd):
    return run_ampc(*args, cwd=cwd)  # the command line in this process: no 4 s interpreter start per call


@pytest.fixture
def project(tmp_path):
    (tmp_path / "myteacher.py").write_text(TEACHER_MODULE)
    return tmp_path


#: Learners that start from a finished run (`ampc finetune --policy RUN`), not from a config alone.
FROM_A_RUN = ("finetune",)
#: Learners that train on the OCP's costs, which a callable teacher has not.
NEED_AN_OCP = ("dpc",)


@pytest.mark.parametrize("learner", sorted(set(registry()) - set(FROM_A_RUN) - set(NEED_AN_OCP)))
def test_every_learner_runs_with_a_callable_teacher_through_the_cli(project, learner):
    (project / "c.toml").write_text(CONFIG.format(learner=learner))
    command = registry()[learner].command
    rc, out, err = ampc(command, "--config", "c.toml", "--out", "run", "--workers", "1", "--quiet", cwd=project)
    assert rc == 0, err[-2000:]
    metrics = json.loads((project / "run" / "metrics.json").read_text())
    assert metrics["plant"] == "double_integrator" and metrics["teacher"]["kind"] == "callable"
    # the evaluation's reference is the teacher itself: the clipped LQR law
    assert 0.0 <= metrics["mpc"]["inside"]["success_rate"] <= 1.0 and metrics["mpc"]["inside"]["label_failures"] == 0
    assert (project / "run" / "policy" / "policy.onnx").is_file()


def test_collect_label_evaluate_and_validate_take_a_teacher(project):
    rc, _, err = ampc("collect", "--teacher", "myteacher:make_teacher", "--episodes", "4", "--steps", "10",
                      "--out", "data", "--workers", "1", "--quiet", cwd=project)
    assert rc == 0, err
    manifest = json.loads((project / "data" / "manifest.json").read_text())
    assert manifest["config"]["teacher_ref"] == "myteacher:make_teacher" and manifest["counts"]["rows"] == 40
    # train --data takes the plant and the teacher from the data set's manifest
    (project / "t.toml").write_text('[policy]\nhidden = [8]\n[train]\nepochs = 2\n[evaluation]\n'
                                    'episodes_inside = 2\nepisodes_outside = 2\nsteps = 10\ntiming_samples = 2\n')
    rc, _, err = ampc("train", "--data", "data", "--config", "t.toml", "--out", "bc", "--workers", "1", "--quiet",
                      cwd=project)
    assert rc == 0, err
    (project / "s.csv").write_text("p1,v1,p2,v2\n0.5,0.1,0,0\n-1,0.2,0.3,0\n")
    rc, _, err = ampc("label", "--teacher", "myteacher:make_teacher", "--states", "s.csv", "--out", "l.parquet",
                      "--workers", "1", "--quiet", cwd=project)
    assert rc == 0, err
    rc, out, err = ampc("evaluate", "--policy", "bc", "--out", "ev", "--workers", "1", cwd=project)
    assert rc == 0, err
    rc, out, err = ampc("validate", "--policy", "bc", "--samples", "5", "--steps", "10", "--out", "val",
                        "--holdable-horizon", "0", "--workers", "1", "--quiet", cwd=project)
    assert rc == 0, err


@pytest.mark.parametrize("function, message", [
    ("raises", "raised RuntimeError: the license server is down"),
    ("not_a_teacher", "not a Teacher"),
    ("lambda_teacher", "cannot be sent to worker processes"),
    ("bad_cost", "not a CasADi expression"),
    ("bad_weights", "Q must be 4 x 4"),
    ("no_such_function", "has no attribute 'no_such_function'"),
])
def test_a_teacher_that_cannot_be_used_is_one_line_and_leaves_nothing(project, function, message):
    rc, _, err = ampc("collect", "--teacher", f"myteacher:{function}", "--episodes", "2", "--steps", "5",
                      "--out", "data", "--workers", "1", "--quiet", cwd=project)
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert rc != 0 and "Traceback" not in err and len(lines) <= 2 and lines[0].startswith("error:"), err
    assert message in " ".join(lines), err
    assert not (project / "data").exists()


def test_a_teacher_returning_the_wrong_shape_is_one_line(project):
    (project / "c.toml").write_text(CONFIG.format(learner="dagger").replace("make_teacher", "bad_shape"))
    rc, _, err = ampc("dagger", "--config", "c.toml", "--out", "run", "--workers", "1", "--quiet", cwd=project)
    assert rc != 0 and "Traceback" not in err and "must return controls of shape" in err, err


def test_a_module_that_is_not_importable_says_how_to_fix_it(tmp_path):
    rc, _, err = ampc("collect", "--teacher", "nowhere.mod:make", "--out", "d", "--episodes", "1", cwd=tmp_path)
    assert rc != 0 and "PYTHONPATH" in err and not (tmp_path / "d").exists()


def test_the_readme_plant_example_resolves_from_the_repository_root():
    """`--plant examples.pendulum_cart:make_plant` from the repository root, through the installed
    `ampc` script (whose sys.path lacks the current directory: before, "No module named 'examples'")."""
    from pathlib import Path

    import ampc as package

    root = Path(package.__file__).resolve().parents[2]
    script = Path(sys.executable).parent / "ampc"
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([str(script), "plants", "--plant", "examples.pendulum_cart:make_plant"],
                          capture_output=True, text=True, cwd=root, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "cart_pendulum" in proc.stdout


DOMPC_CONFIG = textwrap.dedent('''
    name = "tiny-cstr-{learner}"
    learner = "{learner}"
    teacher = "examples.cstr_do_mpc:make_teacher"

    [data]
    episodes = 3
    steps = 8
    chunk_episodes = 3

    [dagger]
    d0_episodes = 3
    iterations = 1
    episodes_per_iteration = 2
    steps = 8

    [falsify]
    d0_episodes = 3
    rounds = 1
    budget = 4
    top_k = 2
    steps = 8
    max_counterexamples = 1

    [policy]
    hidden = [16]

    [train]
    epochs = 2

    [evaluation]
    episodes_inside = 2
    episodes_outside = 0
    steps = 8
    timing_samples = 2
    holdable_horizon = 0
''')

NOT_SET_UP = textwrap.dedent('''
    def make_teacher():
        import do_mpc

        from ampc.teacher import from_do_mpc
        from examples.cstr_do_mpc import template_model

        return from_do_mpc(do_mpc.controller.MPC(template_model()), state_box=[[0, 1]] * 4)
''')


def _repo_root():
    from pathlib import Path

    import ampc as package

    return Path(package.__file__).resolve().parents[2]


@pytest.mark.parametrize("learner", sorted(set(registry()) - set(FROM_A_RUN) - set(NEED_AN_OCP)))
def test_every_learner_runs_with_a_do_mpc_teacher_through_the_cli(tmp_path, learner):
    """do-mpc's CSTR (examples/cstr_do_mpc.py) as the teacher, by import path, at a tiny size."""
    pytest.importorskip("do_mpc")
    (tmp_path / "c.toml").write_text(DOMPC_CONFIG.format(learner=learner))
    rc, _, err = ampc(registry()[learner].command, "--config", tmp_path / "c.toml", "--out", tmp_path / "run",
                      "--workers", "1", "--quiet", cwd=_repo_root())
    assert rc == 0, err[-2000:]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["plant"] == "cstr" and metrics["teacher"]["kind"] == "do-mpc"
    names = json.loads((tmp_path / "run" / "policy" / "policy.json").read_text())["spec"]["state_names"]
    assert names[-2:] == ["F_prev", "Q_dot_prev"]  # do-mpc's rterm makes the previous control an input


def test_a_do_mpc_mpc_that_is_not_set_up_is_one_line(tmp_path):
    pytest.importorskip("do_mpc")
    (tmp_path / "notsetup.py").write_text(NOT_SET_UP)
    env = {**__import__("os").environ, "PYTHONPATH": str(_repo_root())}
    proc = subprocess.run([sys.executable, "-m", "ampc", "collect", "--teacher", "notsetup:make_teacher",
                           "--episodes", "1", "--steps", "2", "--out", "d"], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and "setup()" in proc.stderr, proc.stderr
    assert not (tmp_path / "d").exists()


def test_finetune_refuses_a_teacher_without_an_ocp_in_one_line(project):
    """A callable teacher has no OCP to fine-tune on: `ampc finetune` says so, after the run it starts from."""
    (project / "c.toml").write_text(CONFIG.format(learner="bc"))
    rc, out, err = ampc("train", "--config", "c.toml", "--out", "run", "--workers", "1", "--quiet", cwd=project)
    assert rc == 0, err[-2000:]
    rc, out, err = ampc("finetune", "--policy", "run", "--out", "ft", "--workers", "1", "--quiet", cwd=project)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:") and "OCP" in lines[0], err
    (project / "d.toml").write_text(CONFIG.format(learner="dpc"))  # nor DPC from scratch
    rc, out, err = ampc("dpc", "--config", "d.toml", "--out", "dpc", "--workers", "1", "--quiet", cwd=project)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and len(lines) == 1 and "has no OCP" in lines[0], err
