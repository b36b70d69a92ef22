"""Issue 11's setpoint example at a tiny size: the cart-pole moving its cart to pos_ref, DAgger
from the example's config, evaluated on setpoint schedules (examples/cartpole_setpoint.py)."""

import json
from pathlib import Path

import numpy as np
import pytest

from ampc.run.config import load_config
from ampc.evaluate.parameters import target_parameters
from ampc.run.build import build_teacher
from ampc.run.experiment import run_experiment
from ampc.sim import rollout, teacher_parameter_names
from ampc.teacher import MPCConfig
from examples.cartpole_setpoint import make_teacher

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "examples" / "cartpole-setpoint.toml"
pytestmark = pytest.mark.xdist_group("cartpole-setpoint")


def test_the_mpc_moves_the_cart_to_the_commanded_position():
    teacher = make_teacher(MPCConfig(jit=False), horizon=30)  # interpreted: 160 labels cost less than a compile
    assert teacher_parameter_names(teacher) == ("pos_ref",)
    assert target_parameters(teacher.ocp) == (0,)
    p = np.array([[0.4], [-0.3]])
    run = rollout(teacher.label, teacher.plant, np.zeros((2, 4)), 80, params=p, parameter_names=["pos_ref"])
    np.testing.assert_allclose(run.states[:, -1, 0], p[:, 0], atol=0.05)
    assert np.all(np.abs(run.states[:, -1, 2]) < 0.015)  # upright


def test_dagger_on_setpoint_schedules_from_the_example_config(tmp_path):
    cfg = load_config(CONFIG)
    assert cfg.evaluation.setpoint_every > 0
    cfg = cfg.with_updates(mpc={"jit": False})  # interpreted: ~100 labels cost less than a compile
    assert teacher_parameter_names(build_teacher(cfg)) == ("pos_ref",)
    small = cfg.with_updates(
        dagger={"d0_episodes": 3, "iterations": 1, "episodes_per_iteration": 1, "steps": 15, "evaluate_every": 1},
        policy={"hidden": [16, 16]}, train={"epochs": 2, "batch_size": 32},
        evaluation={"episodes_inside": 2, "steps": 30, "setpoint_every": 10, "timing_samples": 3,
                    "holdable_horizon": 0})
    metrics = run_experiment(small, tmp_path / "run", workers=1, progress=False)
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["evaluation"]["parameters"]["setpoints"] == ["pos_ref"]
    assert saved["evaluation"]["parameters"]["setpoint_every"] == 10
    assert saved["evaluation"]["parameters"]["policy_takes_parameters"] is True
    bins = saved["policy"]["inside"]["by_parameter"]["pos_ref"]["bins"]
    assert sum(b["episodes"] for b in bins) == 2
    assert metrics["policy"]["inside"]["episodes"] == 2
    plots = tmp_path / "run" / "plots"
    assert (plots / "by_parameter.png").is_file() and (plots / "setpoint_tracking.png").is_file()
    report = (tmp_path / "run" / "report.html").read_text()
    assert "Results per parameter bin" in report and "setpoint schedule" in report


def test_dagger_rollouts_follow_setpoint_schedules(tmp_path):
    """dagger.setpoint_every = K: each rollout's pos_ref changes at every multiple of K steps, and
    each visited state is labelled with its own step's setpoint (as the evaluation's schedules)."""
    from ampc.data import Dataset

    cfg = load_config(CONFIG).with_updates(mpc={"jit": False})
    small = cfg.with_updates(
        dagger={"d0_episodes": 2, "iterations": 1, "episodes_per_iteration": 3, "steps": 12, "evaluate_every": 1,
                "setpoint_every": 4},
        policy={"hidden": [16, 16]}, train={"epochs": 2, "batch_size": 32},
        evaluation={"episodes_inside": 1, "steps": 12, "setpoint_every": 4, "timing_samples": 2,
                    "holdable_horizon": 0})
    run_experiment(small, tmp_path / "run", workers=1, progress=False)
    table = Dataset.open(tmp_path / "run" / "data").table()
    it, ep, st = (table.column(c).to_numpy() for c in ("iteration", "episode", "step"))
    ref = table.column("pos_ref").to_numpy()
    for e in range(3):
        rows = (it == 1) & (ep == e)
        order = np.argsort(st[rows])
        steps, p = st[rows][order], ref[rows][order]
        assert list(steps) == list(range(12))
        segments = [p[k:k + 4] for k in (0, 4, 8)]
        assert all(np.all(s == s[0]) for s in segments)  # constant within a segment
        assert len({s[0] for s in segments}) == 3  # a new draw at steps 4 and 8
        assert np.all((p >= -0.5) & (p <= 0.5))
    # D0 keeps one setpoint per MPC episode
    for e in np.unique(ep[it == 0]):
        assert len(np.unique(ref[(it == 0) & (ep == e)])) == 1


def test_setpoint_schedules_need_a_setpoint(tmp_path):
    from ampc.run.config import parse_config
    from ampc.errors import AmpcError

    cfg = parse_config({"name": "no-setpoint", "learner": "dagger", "data": {"steps": 5},
                        "dagger": {"d0_episodes": 1, "iterations": 1, "episodes_per_iteration": 1, "steps": 5,
                                   "setpoint_every": 2},
                        "policy": {"hidden": [8]}, "train": {"epochs": 1},
                        "evaluation": {"episodes_inside": 1, "episodes_outside": 0, "steps": 5}})
    with pytest.raises(AmpcError, match="setpoint_every needs an OCP whose target"):
        run_experiment(cfg, tmp_path / "run", workers=1, progress=False)
