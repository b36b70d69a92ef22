"""`ampc dpc`: a fresh network trained on the closed loop alone (no MPC solve, no label), then
evaluated and reported like any run; its settings are fine-tuning's with DPC's defaults; bad
inputs are one line."""

import json

import numpy as np
import pytest
import torch

from tests.inprocess import run_ampc

SMALL = ('learner = "dpc"\nplant = "double_integrator"\n[policy]\nhidden = [16, 16]\n'
         '[evaluation]\nepisodes_inside = 4\nepisodes_outside = 4\nsteps = 20\ntiming_samples = 5\nholdable_horizon = 0\n'
         '[dpc]\nhorizons = [3, 5]\nepochs = 2\nstarts = 64\nbatch_size = 32\nfalsifier_budget = 32\nfalsifier_steps = 20\n')


def test_dpc_trains_a_fresh_network_with_no_label(tmp_path):
    (tmp_path / "c.toml").write_text(SMALL)
    rc, out, err = run_ampc("dpc", "--config", "c.toml", "--out", "dpc", "--workers", "1", "--quiet", cwd=tmp_path)
    assert rc == 0, err
    run = tmp_path / "dpc"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["run"]["learner"] == "dpc" and metrics["run"]["labels"] == 0 and metrics["run"]["dpc_seconds"] > 0
    log = json.loads((run / "dpc.json").read_text())
    assert [s["horizon"] for s in log["stages"]] == [3, 5] and len(log["history"]) == 4
    assert all(row["imitation"] == 0 for row in log["history"])  # nothing imitated
    assert all(s["starts"].get("dataset", 0) == 0 for s in log["stages"])  # no data set's states
    assert (run / "policy" / "policy.safetensors").is_file() and (run / "report.html").is_file()
    assert "DPC" in out


def test_dpc_lowers_the_closed_loop_cost_of_a_fresh_network(double_integrator):
    """On the double integrator (LQR terminal cost, no active constraint) a few epochs from scratch
    lower the closed-loop objective of 20-step rollouts from fixed starts a hundredfold; the same
    generator gives the same weights."""
    from ampc.learners.dpc import DPCConfig
    from ampc.learners.finetune import closed_loop_objective, finetune
    from ampc.ocp import OCP
    from ampc.policy import Policy

    ocp = OCP(double_integrator)
    fresh = Policy.from_plant(double_integrator, hidden=(16, 16), seed=1)
    x0 = np.random.default_rng(3).uniform(-0.5, 0.5, size=(64, 4)) * (double_integrator.state_box[:, 1] - double_integrator.state_box[:, 0])
    cfg = DPCConfig(horizons=(10, 20), epochs=15, starts=256, batch_size=64, falsifier_share=0.0, uniform_scale=1.0)

    def cost(policy):
        return float(closed_loop_objective(policy, ocp, x0, horizon=20).mean())

    trained, _ = finetune(fresh, ocp=ocp, settings=cfg, rng=np.random.default_rng(0))
    again, _ = finetune(fresh, ocp=ocp, settings=cfg, rng=np.random.default_rng(0))
    assert cost(trained) < 0.05 * cost(fresh)  # about 1/100 of it
    for a, b in zip(trained.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)


def test_dpc_defaults_are_fine_tunings_keys_with_larger_steps():
    from ampc.learners.dpc import DPCConfig
    from ampc.learners.finetune import FinetuneConfig

    dpc, ft = DPCConfig(), FinetuneConfig()
    assert set(dpc.__dict__) == set(ft.__dict__)
    assert (dpc.learning_rate, dpc.epochs, dpc.imitation_weight, dpc.dataset_share) == (1e-3, (190,) * 3, 0.0, 0.0)
    assert dpc.horizons == ft.horizons and dpc.box_quadratic == ft.box_quadratic


@pytest.mark.parametrize("setting, message", [
    ("dpc.start=runs/x", "dpc trains a fresh network"),
    ("dpc.imitation_weight=1", "no labels to imitate"),
    ("dpc.dataset_share=0.5", "no data set"),
    ("dpc.learning_rate=-1", "learning_rate must be positive"),
])
def test_dpc_bad_settings_are_one_line(tmp_path, setting, message):
    (tmp_path / "c.toml").write_text(SMALL)
    rc, out, err = run_ampc("dpc", "--config", "c.toml", "--set", setting, "--out", "dpc", cwd=tmp_path)
    assert rc == 2 and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "dpc" / "metrics.json").exists()
