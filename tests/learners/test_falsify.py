"""The falsifier (planted failures, the MPC, the gradient phase) and the counterexample-guided learner."""

import json
import shutil

import casadi as ca
import numpy as np
import pytest
import torch

from ampc.data import sample_initial_states
from ampc.errors import AmpcError
from ampc.evaluate import episode_success
from ampc.falsifier import Falsification, failure_measure, falsify, project, torch_rollout
from ampc.plants import Plant
from ampc.plants.differentiable import torch_step
from ampc.policy import Policy
from ampc.sim import rollout
from ampc.teacher import MPCTeacher
from ampc.teacher.mpc import lqr


def integrators() -> Plant:
    """Two integrators x' = u in the box [-1, 1]^2, |u| <= 2: clipped LQR succeeds from everywhere."""
    return Plant(name="integrators", state_names=("a", "b"), state_units=("m", "m"), control_names=("ua", "ub"),
                 control_units=("m/s", "m/s"), state_box=[[-1.0, 1.0], [-1.0, 1.0]],
                 control_bounds=[[-2.0, 2.0], [-2.0, 2.0]], dt=0.1,
                 dynamics=lambda x, u, p: ca.vertcat(u[0], u[1]), cost_q=(1.0, 1.0), cost_r=(0.1, 0.1))


class LinearPolicy(torch.nn.Module):
    """``u = clip(-gain * K x)``, except ``u = u_high`` (pushing outwards) where a > corner and b > corner."""

    def __init__(self, plant: Plant, k: np.ndarray, *, gain: float = 1.0, corner: float | None = None):
        super().__init__()
        self.register_buffer("k", torch.tensor(gain * np.asarray(k)))
        self.register_buffer("lo", torch.tensor(plant.u_low))
        self.register_buffer("hi", torch.tensor(plant.u_high))
        self.corner = corner

    def forward(self, x):
        u = torch.clamp(-x @ self.k.T, self.lo, self.hi)
        if self.corner is not None:
            wrong = (x[:, 0] > self.corner) & (x[:, 1] > self.corner)
            u = torch.where(wrong[:, None], self.hi.expand_as(u), u)
        return u

    def act(self, states):
        with torch.no_grad():
            return self(torch.as_tensor(np.atleast_2d(states), dtype=torch.float64)).numpy()


@pytest.fixture(scope="module")
def plant():
    return integrators()


@pytest.fixture(scope="module")
def k_lqr(plant):
    return lqr(plant, np.diag(plant.cost_q), np.diag(plant.cost_r))[0]


def test_planted_corner_failure_is_found_and_only_there(plant, k_lqr):
    bad = LinearPolicy(plant, k_lqr, corner=0.6)
    res = falsify(bad, plant, budget=256, steps=60, rng=np.random.default_rng(0))
    assert isinstance(res, Falsification) and res.found >= 3
    x = res.counterexamples
    assert np.all((x[:, 0] > 0.6) & (x[:, 1] > 0.6))  # every counterexample starts in the corner
    assert res.trajectories.shape == (res.found, 61, 2)
    np.testing.assert_array_equal(res.trajectories[:, 0], x)
    assert not episode_success(plant, rollout(bad.act, plant, x, 60).states).any()  # they do fail
    assert np.all(res.measures > 0) and np.all(np.diff(res.measures) <= 0)  # most severe first
    assert res.budget_used <= res.budget == 256 and res.candidates_tried >= 128
    # the same controller without the planted corner has no counterexample within the same budget
    good = falsify(LinearPolicy(plant, k_lqr), plant, budget=256, steps=60, rng=np.random.default_rng(0))
    assert good.found == 0 and good.counterexamples.shape == (0, 2)


def test_gradient_phase_finds_what_few_samples_miss(plant, k_lqr):
    # a slow law: from a state with max_i |z_i| > 0.9 the final state misses the target set
    gain_needed = (1 - (0.05 / 0.9) ** (1 / 60)) / 0.1  # (1 - 0.1 g)^60 * 0.9 = 0.05
    k = gain_needed * np.eye(2)
    slow = LinearPolicy(plant, k)
    x0 = sample_initial_states(plant, 2000, "inside", np.random.default_rng(5))
    fails = ~episode_success(plant, rollout(slow.act, plant, x0, 60).states)
    np.testing.assert_allclose(fails.mean(), 1 - 0.9**2, atol=0.03)  # the planted shell: 19% of the box
    res = falsify(slow, plant, budget=80, steps=60, rng=np.random.default_rng(3), sample_fraction=0.05, top_k=4)
    s = res.summary()
    assert s["by_gradient"] >= 1 and s["gradient_steps"] >= 1 and res.budget_used <= 80
    grad = res.counterexamples[res.found_by == "gradient"]
    assert np.all(np.max(np.abs(grad), axis=1) > 0.9 - 1e-9)  # moved out into the failing shell
    assert not episode_success(plant, rollout(slow.act, plant, grad, 60).states).any()


def test_outside_region_counterexamples_stay_in_the_shell(plant, k_lqr):
    bad = LinearPolicy(plant, k_lqr, corner=0.6)
    res = falsify(bad, plant, region="outside", budget=128, steps=60, rng=np.random.default_rng(1))
    assert res.found >= 1 and res.region == "outside"
    assert not plant.in_box(res.counterexamples).any() and plant.in_box(res.counterexamples, 1.5).all()


def test_mpc_has_no_counterexample_on_a_small_budget(bicycle):
    """The MPC meets the criterion from ~97% of inside states (its rare failures graze 1.05 x the box
    in theta from extreme corners), so 24 samples of this seed hold none; there is no gradient phase."""
    res = falsify(MPCTeacher(bicycle).label, bicycle, budget=24, steps=250, rng=np.random.default_rng(1))
    assert res.found == 0 and res.gradient_steps == 0
    assert res.candidates_tried == res.budget_used == 24


def test_failure_measure_sign_is_the_success_verdict(bicycle):
    teacher = MPCTeacher(bicycle)
    k = np.array(teacher.K)

    def act(x):
        return np.clip(-x @ k.T, bicycle.u_low, bicycle.u_high)

    trajs = []
    for region, seed in (("inside", 0), ("outside", 1)):
        x0 = sample_initial_states(bicycle, 150, region, np.random.default_rng(seed))
        trajs.append(rollout(act, bicycle, x0, 120).states)
    far = np.tile([3.0, 0, 0, 0], (1, 121, 1))  # never enters the box
    bad = np.array(trajs[0][:1])
    bad[0, 50, 1] = np.nan  # not finite
    x = np.concatenate([*trajs, far, bad])
    ok = episode_success(bicycle, x)
    assert 0.05 < ok.mean() < 0.95  # both verdicts occur
    hard = failure_measure(bicycle, x).numpy()
    np.testing.assert_array_equal(hard > 0, ~ok)
    soft = failure_measure(bicycle, x, temperature=0.01).numpy()
    entered = bicycle.in_box(x).any(axis=1)  # without the (smooth) min of the entry term
    assert np.all(soft[entered] >= hard[entered] - 1e-12)
    assert np.all(np.abs(soft - hard) <= 0.01 * np.log(2 * 121 * 4) + 1e-12)
    assert np.mean(np.abs(soft - hard)) > 1e-3  # the smoothing does change the values


def test_torch_rollout_reproduces_the_exact_simulation(bicycle):
    policy = Policy.from_plant(bicycle, hidden=(32, 32), seed=3)
    x0 = sample_initial_states(bicycle, 20, "inside", np.random.default_rng(2))
    exact = rollout(policy.act, bicycle, x0, 40).states
    x = torch.tensor(x0, requires_grad=True)
    traj = torch_rollout(policy, torch_step(bicycle), x, 40)
    np.testing.assert_allclose(traj.detach().numpy(), exact, atol=1e-5)
    (g,) = torch.autograd.grad(failure_measure(bicycle, traj, temperature=0.01).sum(), x)
    assert torch.isfinite(g).all() and (g.abs().sum(dim=1) > 0).all()
    assert all(p.grad is None for p in policy.parameters())  # the network's weights are left alone


def test_project_into_the_regions(bicycle):
    x = np.array([[3.0, 0.1, -5.0, 0.2], [0.5, 0.5, 0.5, 0.5], [1.9, -0.1, 0.0, 0.0]])
    inside = project(bicycle, x, "inside")
    np.testing.assert_allclose(inside, [[2.0, 0.1, -1.0, 0.2], [0.5, 0.5, 0.5, 0.5], [1.9, -0.1, 0.0, 0.0]])
    out = project(bicycle, x, "outside")
    assert not bicycle.in_box(out).any() and bicycle.in_box(out, 1.5).all()
    np.testing.assert_allclose(out[0], [3.0, 0.1, -1.5, 0.2])
    assert out[2, 0] > 2.0 and np.allclose(out[2, 1:], x[2, 1:])  # the coordinate nearest the edge moved



def test_project_outside_keeps_previous_controls_within_their_bounds(bicycle):
    """Outside projection of an input-rate plant's states moves a physical state past B, never u_prev."""
    augmented = bicycle.with_previous_control()
    u_edge = bicycle.u_high * 1.4  # u_prev beyond the bounds, physical states inside B
    x = np.array([[0.5, 0.5, 0.5, 0.5, *u_edge], [3.0, 0.1, -5.0, 0.2, *(-u_edge)]])
    out = project(augmented, x, "outside")
    np.testing.assert_allclose(out[:, 4:], [bicycle.u_high, bicycle.u_low])
    assert not bicycle.in_box(out[:, :4]).any() and bicycle.in_box(out[:, :4], 1.5).all()
    np.testing.assert_allclose(out[1, :4], project(bicycle, x[1:, :4], "outside")[0])

def test_same_seed_same_result_and_bad_input(plant, k_lqr):
    bad = LinearPolicy(plant, k_lqr, corner=0.6)
    a = falsify(bad, plant, budget=64, steps=30, rng=np.random.default_rng(9))
    b = falsify(bad, plant, budget=64, steps=30, rng=np.random.default_rng(9))
    np.testing.assert_array_equal(a.counterexamples, b.counterexamples)
    assert a.summary() == b.summary() and json.dumps(a.summary())
    with pytest.raises(AmpcError, match="region"):
        falsify(bad, plant, region="everywhere", rng=np.random.default_rng(0))
    with pytest.raises(AmpcError, match="budget"):
        falsify(bad, plant, budget=0, rng=np.random.default_rng(0))


# ---------------------------------------------------------------------- the learner, end to end
#: Appended to the learners' tiny config (tests/learners/conftest.py): D0 = its 12 episodes of 60 steps.
FALSIFY_SECTION = """
[falsify]
d0_episodes = 12
rounds = 2
budget = 48
steps = 60
top_k = 4
max_counterexamples = 3
evaluate_every = 1
"""


@pytest.mark.slow
def test_falsify_learner_end_to_end_and_resume(tmp_path, tiny_config, cli, bicycle):
    """Through the CLI at a tiny size (~40 s): outputs, data provenance, numbers, then resume."""
    from ampc.data import Dataset, table_arrays

    config = tiny_config("falsify")
    config.write_text(config.read_text() + FALSIFY_SECTION)
    run = tmp_path / "run"
    out = cli("falsify", "--config", config, "--out", run, "--workers", "2", "--quiet")
    assert "counterexamples found per round" in out and "report:" in out
    for name in ("config.toml", "metrics.json", "train_log.csv", "report.html", "state.json", "policy/policy.onnx",
                 "plots/states_inside.png", *(f"iterations/it{i:02d}/metrics.json" for i in range(3))):
        assert (run / name).exists(), name
    m = json.loads((run / "metrics.json").read_text())
    rounds = m["falsify"]
    assert [r["round"] for r in rounds] == [0, 1, 2] and m["run"]["stopped_at"] is None
    state = json.loads((run / "state.json").read_text())
    table = Dataset.open(run / "data").table()
    it = table.column("iteration").to_numpy()
    src = np.array(table.column("source").to_pylist())
    assert (src[it == 0] == "mpc_rollout").all() and (it == 0).sum() == 12 * 60
    for r in rounds:
        assert 0.0 <= r["success_inside"] <= 1.0 and np.isfinite(r["rmse_inside"]) and r["rmse_inside"] > 0
        if r["round"] == 0:
            continue
        info = state["iterations"][str(r["round"])]
        assert r["counterexamples"] >= 1 and info["budget_used"] <= 48  # a tiny policy does fail
        # the round's rows: falsifier-labelled states of at most 3 trajectories of 60 steps
        assert (src[it == r["round"]] == "falsifier").all()
        assert (it == r["round"]).sum() == r["labels_added"] == info["labelled_counterexamples"] * 60 - info[
            "states_not_labelled"] and r["labels_added"] <= 3 * 60
    assert rounds[2]["labels"] == (it <= 2).sum() == len(it)  # every labelled state was trained on (or held out)
    # the aggregated labels are the teacher's own at those states
    xs, us = table_arrays(table, bicycle.state_names, bicycle.control_names, successful_only=False)
    pick = np.flatnonzero(it > 0)[:12]
    np.testing.assert_array_equal(MPCTeacher(bicycle).label(xs[pick]).controls, us[pick])
    # the report shows the per-round table
    assert "counterexamples found per round" in (run / "report.html").read_text()

    # resume: forget round 2 as if the run had been killed during it; round 1 is not redone
    final = (run / "policy" / "policy.safetensors").read_bytes()
    it1 = (run / "iterations" / "it01" / "policy" / "policy.safetensors").stat().st_mtime_ns
    data_hash = Dataset.open(run / "data").content_hash
    state["finished"].remove(2)
    del state["iterations"]["2"]
    (run / "state.json").write_text(json.dumps(state))
    shutil.rmtree(run / "iterations" / "it02")
    cli("falsify", "--config", config, "--out", run, "--workers", "2", "--quiet")
    assert json.loads((run / "state.json").read_text())["finished"] == [0, 1, 2]
    assert (run / "iterations" / "it01" / "policy" / "policy.safetensors").stat().st_mtime_ns == it1
    assert (run / "policy" / "policy.safetensors").read_bytes() == final  # the same round 2, recomputed
    assert Dataset.open(run / "data").content_hash == data_hash


def test_learner_stops_when_the_falsifier_finds_nothing(tmp_path, monkeypatch):
    from ampc.run.config import parse_config
    from ampc.run.experiment import run_experiment
    from ampc.learners import falsify as falsify_module

    calls = []

    def finds_nothing(self, policy, plant, rng):
        calls.append(1)
        empty = np.empty((0, plant.nx))
        return Falsification(counterexamples=empty, trajectories=np.empty((0, self.steps + 1, plant.nx)),
                             measures=np.empty(0), found_by=np.empty(0, dtype=str), candidates_tried=self.budget,
                             budget=self.budget, budget_used=self.budget, gradient_steps=0, region=self.region,
                             steps=self.steps)

    monkeypatch.setattr(falsify_module.FalsifierSettings, "run", finds_nothing)
    cfg = parse_config({"name": "stop", "learner": "falsify", "data": {"steps": 20, "chunk_episodes": 2},
                        "falsify": {"d0_episodes": 4, "rounds": 3, "budget": 8, "steps": 20, "evaluate_every": 2},
                        "policy": {"hidden": [16]}, "train": {"epochs": 2, "batch_size": 32},
                        "evaluation": {"episodes_inside": 2, "episodes_outside": 0, "steps": 20, "timing_samples": 2}})
    m = run_experiment(cfg, tmp_path / "run", workers=1, progress=False)
    assert calls == [1] and m["run"]["stopped_at"] == 1 and m["run"]["last_round"] == 0
    assert [(r["round"], r["trained"], r["counterexamples"]) for r in m["falsify"]] == [(0, True, 0), (1, False, 0)]
    assert not (tmp_path / "run" / "iterations" / "it01").exists()
    # a rerun neither falsifies again nor retrains
    m2 = run_experiment(cfg, tmp_path / "run", workers=1, progress=False)
    assert calls == [1] and m2["falsify"] == m["falsify"]
