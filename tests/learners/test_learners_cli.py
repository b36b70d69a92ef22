"""Each learner end to end at a tiny size through the command line, with its numbers checked."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pytest

from ampc.data import Dataset, table_arrays
from ampc.policy import load_policy
from ampc.teacher import MPCTeacher

RUN_FILES = ("config.toml", "metrics.json", "train_log.csv", "report.html", "policy/policy.safetensors",
             "policy/policy.json", "policy/policy.onnx", "plots/states_inside.png", "plots/states_outside.png")


def check_run(run, *, epochs):
    for name in RUN_FILES:
        assert (run / name).exists(), name
    m = json.loads((run / "metrics.json").read_text())
    assert m["plant"] == "bicycle" and m["evaluation"]["episodes"] == {"inside": 4, "outside": 4}
    assert m["mpc"]["inside"]["success_rate"] == 1.0  # the teacher itself succeeds from inside
    for region in ("inside", "outside"):
        pol = m["policy"][region]
        assert 0.0 <= pol["success_rate"] <= 1.0
        assert np.isfinite(pol["rmse_policy_states"]) and np.isfinite(pol["rmse_expert_states"])
    with open(run / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == epochs
    return m, rows


# Runs that several tests read are built once (module fixtures); their tests share an xdist group
# so that one worker builds each.
BC_RUN = pytest.mark.xdist_group("learners-cli-bc-run")
DAGGER_RUN = pytest.mark.xdist_group("learners-cli-dagger-run")
DAGGER_ITERATIONS = 3


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory, module_tiny_config, cli):
    """The tiny BC run, trained once: (its folder, its config, train's stdout)."""
    run = tmp_path_factory.mktemp("bc") / "bc"
    config = module_tiny_config("bc")
    out = cli("train", "--config", config, "--out", run, "--workers", "2", "--quiet")
    return run, config, out


@pytest.fixture(scope="module")
def dagger_whole(tmp_path_factory, module_tiny_config, cli):
    """The tiny DAgger run of DAGGER_ITERATIONS iterations, uninterrupted: (its folder, its config, stdout)."""
    run = tmp_path_factory.mktemp("dagger") / "whole"
    config = module_tiny_config("dagger", iterations=DAGGER_ITERATIONS)
    out = cli("dagger", "--config", config, "--out", run, "--workers", "2", "--quiet")
    return run, config, out


@BC_RUN
def test_bc_end_to_end(bc_run, cli, bicycle):
    run, config, out = bc_run
    assert "report:" in out
    m, log = check_run(run, epochs=30)
    assert float(log[-1]["train_loss"]) < 0.2 * float(log[0]["train_loss"])  # it learned
    # on the MPC's own states, imitation must be much closer than doing nothing (u = 0)
    ds = Dataset.open(next((run / "data").glob("rollouts-*")))
    assert ds.rows == 12 * 60
    states, controls = ds.arrays()
    zero_rmse = np.sqrt(np.mean(controls**2))
    assert m["policy"]["inside"]["rmse_expert_states"] < 0.5 * zero_rmse
    # the sidecar ties the policy to its training data
    sidecar = json.loads((run / "policy" / "policy.json").read_text())
    assert sidecar["training_data"]["content_hash"] == ds.content_hash
    policy = load_policy(run / "policy")
    assert np.all(np.abs(policy.act(states * 100)) <= 10.0 + 1e-6)
    # rerunning a finished run with the same config redoes nothing (reproduce resumes this way)
    stamp = (run / "train_log.csv").stat().st_mtime_ns
    cli("train", "--config", config, "--out", run, "--quiet")
    assert (run / "train_log.csv").stat().st_mtime_ns == stamp
    assert json.loads((run / "metrics.json").read_text()) == m
    timing = json.loads((run / "wall_time.json").read_text())
    assert timing["invocations"] == 1 and timing["seconds"] > 0  # the no-op rerun adds nothing


def test_perturbed_end_to_end(tmp_path, tiny_config, cli, bicycle):
    run = tmp_path / "pert"
    cli("train", "--config", tiny_config("perturbed"), "--out", run, "--workers", "2", "--quiet")
    check_run(run, epochs=30)
    clean = Dataset.open(next((run / "data").glob("rollouts-*"))).table()
    noisy = Dataset.open(next((run / "data").glob("perturbed-*"))).table()
    assert noisy.num_rows == clean.num_rows == 12 * 60
    assert set(noisy.column("source").to_pylist()) == {"perturbed"}
    xs, _ = table_arrays(clean, bicycle.state_names, bicycle.control_names, successful_only=False)
    xn, un = table_arrays(noisy, bicycle.state_names, bicycle.control_names, successful_only=False)
    half = (bicycle.state_box[:, 1] - bicycle.state_box[:, 0]) / 2
    ratio = np.std(xn - xs, axis=0) / half
    np.testing.assert_allclose(ratio, 0.1, rtol=0.15)  # sigma = 0.1 of the half-width
    # each perturbed state's label is the teacher's label at that state
    pick = np.random.default_rng(0).choice(len(xn), 15, replace=False)
    np.testing.assert_array_equal(MPCTeacher(bicycle).label(xn[pick]).controls, un[pick])


@DAGGER_RUN
def test_dagger_end_to_end(dagger_whole, bicycle):
    run, _, out = dagger_whole
    assert "RMSE" in out
    m = json.loads((run / "metrics.json").read_text())
    iterations = list(range(DAGGER_ITERATIONS + 1))
    assert [r["iteration"] for r in m["dagger"]] == iterations
    for i in iterations:
        assert (run / "iterations" / f"it{i:02d}" / "policy" / "policy.safetensors").exists()
    table = Dataset.open(run / "data").table()
    it = table.column("iteration").to_numpy()
    src = np.array(table.column("source").to_pylist())
    assert (src[it == 0] == "mpc_rollout").all() and (it == 0).sum() == 12 * 60
    for k in iterations[1:]:
        assert (src[it == k] == "dagger").all()
        assert 0 < (it == k).sum() <= 4 * 60
    # the aggregated states' labels come from the teacher: relabel a sample and compare
    xs, us = table_arrays(table, bicycle.state_names, bicycle.control_names, successful_only=False)
    pick = np.flatnonzero(it > 0)[np.random.default_rng(1).choice((it > 0).sum(), 15, replace=False)]
    np.testing.assert_array_equal(MPCTeacher(bicycle).label(xs[pick]).controls, us[pick])
    # training sizes grow with aggregation
    state = json.loads((run / "state.json").read_text())
    sizes = [state["iterations"][str(i)]["train_size"] for i in iterations]
    assert all(a < b for a, b in zip(sizes, sizes[1:]))


def _dagger_proc(config, run):
    return subprocess.Popen([sys.executable, "-m", "ampc.cli", "dagger", "--config", str(config), "--out", str(run),
                             "--workers", "2", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)


@DAGGER_RUN
def test_interrupted_dagger_resumes_from_last_finished_iteration(tmp_path, dagger_whole, cli):
    whole, config, _ = dagger_whole  # the uninterrupted run of the same config
    part = tmp_path / "part"
    proc = _dagger_proc(config, part)
    state = part / "state.json"
    deadline = time.time() + 300
    while time.time() < deadline:
        if state.exists() and 1 in json.loads(state.read_text()).get("finished", []):
            break
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = json.loads(state.read_text())["finished"]
    assert 1 in finished and 3 not in finished
    it1 = (part / "iterations" / "it01" / "policy" / "policy.safetensors").read_bytes()
    cli("dagger", "--config", config, "--out", part, "--workers", "2", "--quiet")
    assert json.loads(state.read_text())["finished"] == [0, 1, 2, 3]
    assert (part / "iterations" / "it01" / "policy" / "policy.safetensors").read_bytes() == it1  # not retrained
    # the resumed run equals the uninterrupted one: same data, same final weights
    assert Dataset.open(part / "data").content_hash == Dataset.open(whole / "data").content_hash
    a = (part / "policy" / "policy.safetensors").read_bytes()
    b = (whole / "policy" / "policy.safetensors").read_bytes()
    assert a == b


@BC_RUN
def test_evaluate_command(tmp_path, bc_run, cli):
    run = bc_run[0]
    ev = tmp_path / "ev"
    cli("evaluate", "--policy", run, "--out", ev, "--episodes-inside", "3", "--episodes-outside", "2", "--workers", "2")
    m = json.loads((ev / "metrics.json").read_text())
    assert m["evaluation"]["episodes"] == {"inside": 3, "outside": 2}
    assert (ev / "report.html").exists()
    # the same evaluation states give the same metrics (determinism)
    cli("evaluate", "--policy", run, "--out", tmp_path / "ev2", "--episodes-inside", "3", "--episodes-outside", "2", "--workers", "1")
    m2 = json.loads((tmp_path / "ev2" / "metrics.json").read_text())
    assert m2["policy"]["inside"]["rmse_policy_states"] == m["policy"]["inside"]["rmse_policy_states"]
    assert m2["policy"]["outside"]["success_rate"] == m["policy"]["outside"]["success_rate"]
