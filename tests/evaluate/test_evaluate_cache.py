"""The on-disk cache of MPC reference rollouts: reused, invalidated, written without pickle."""

import numpy as np
import pytest

import ampc.sim as sim
from ampc.evaluate import default_cache_dir, load_rollout, mpc_reference, reference_key
from ampc.parallel import make_executor
from ampc.ocp import OCP
from ampc.plants import make_bicycle
from ampc.teacher import MPCConfig, MPCTeacher

X0 = np.array([[0.5, -0.3, 0.2, 0.1], [1.0, 1.0, -0.5, 0.3]])
STEPS = 10


@pytest.fixture
def counted(monkeypatch):
    calls = []  # episodes per computed task
    real = sim.teacher_rollout_task

    def task(args):
        calls.append(len(args[1]))
        return real(args)

    monkeypatch.setattr(sim, "teacher_rollout_task", task)
    return calls


def test_reference_cache_reused_and_invalidated(tmp_path, counted):
    plant, cfg, ex = make_bicycle(), MPCConfig(), make_executor(1)
    first = mpc_reference(MPCTeacher.shared(plant, cfg), X0, STEPS, ex, cache_dir=tmp_path)
    n = len(counted)
    assert n >= 1
    again = mpc_reference(MPCTeacher.shared(plant, cfg), X0, STEPS, ex, cache_dir=tmp_path)
    assert len(counted) == n  # nothing recomputed
    assert np.array_equal(first.states, again.states) and np.array_equal(first.controls, again.controls)
    for f in ("controls", "success", "iterations", "solve_time_s", "cost"):
        assert np.array_equal(getattr(first.labels, f), getattr(again.labels, f))
    assert list(again.labels.status) == list(first.labels.status) and again.labels.status.dtype == object

    changes = [
        (plant.with_mismatch(L=1.1), cfg, X0, STEPS),
        (OCP(plant, horizon=10), cfg, X0, STEPS),
        (plant, cfg, X0 + np.array([0.0, 0.0, 0.0, 1e-9]), STEPS),
        (plant, cfg, X0, STEPS + 1),
    ]
    for p, c, x, s in changes:
        before = len(counted)
        mpc_reference(MPCTeacher.shared(p, c), x, s, ex, cache_dir=tmp_path)
        assert len(counted) > before, (p, c, s)
    assert len(list(tmp_path.glob("*.npz"))) == 1 + len(changes)
    assert not list(tmp_path.glob("*.tmp"))  # written atomically, no leftovers


def test_cache_off_always_computes(tmp_path, counted):
    plant, ex = make_bicycle(), make_executor(1)
    mpc_reference(MPCTeacher.shared(plant, MPCConfig()), X0, STEPS, ex, cache=False, cache_dir=tmp_path)
    mpc_reference(MPCTeacher.shared(plant, MPCConfig()), X0, STEPS, ex, cache=False, cache_dir=tmp_path)
    assert sum(counted) == 2 * len(X0) and not list(tmp_path.iterdir())


def test_cache_file_loads_without_pickle_and_damage_is_recomputed(tmp_path, counted):
    plant, ex = make_bicycle(), make_executor(1)
    mpc_reference(MPCTeacher.shared(plant, MPCConfig()), X0, STEPS, ex, cache_dir=tmp_path)
    (path,) = tmp_path.glob("*.npz")
    with np.load(path, allow_pickle=False) as data:
        assert data["states"].shape == (2, STEPS + 1, 4)
        assert data["labels_status"].dtype.kind == "U"
    assert load_rollout(path).labels.controls.shape == (2 * STEPS, 2)
    path.write_bytes(b"not a zip file")
    ro = mpc_reference(MPCTeacher.shared(plant, MPCConfig()), X0, STEPS, ex, cache_dir=tmp_path)
    assert sum(counted) == 2 * len(X0) and ro.states.shape == (2, STEPS + 1, 4)
    assert load_rollout(path).states.shape == (2, STEPS + 1, 4)


def test_key_and_default_dir(monkeypatch, tmp_path):
    plant = make_bicycle()
    k = reference_key(MPCTeacher.shared(plant, MPCConfig()), X0, STEPS)
    assert k == reference_key(MPCTeacher.shared(make_bicycle(), MPCConfig()), X0.copy(), STEPS)
    assert k != reference_key(MPCTeacher.shared(plant, MPCConfig(solver="ipopt")), X0, STEPS)
    assert k != reference_key(MPCTeacher.shared(plant, MPCConfig()), X0, STEPS, simulator=plant.with_mismatch(substeps=4))
    monkeypatch.setenv("AMPC_CACHE_DIR", str(tmp_path))
    assert default_cache_dir() == tmp_path / "reference"
    monkeypatch.delenv("AMPC_CACHE_DIR")
    assert default_cache_dir().parts[-3:] == (".cache", "ampc", "reference")
