"""Tests of ampc.policy: architecture, saturation, ONNX export and the policy files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ampc.errors import AmpcError, DataError
from ampc.plants import load_plant
from ampc.policy import Policy, PolicySpec, load_policy, read_sidecar, save_policy


@pytest.fixture(scope="module")
def plant():
    return load_plant("bicycle")


def _states(plant, n, scale=1.0, seed=0):
    rng = np.random.default_rng(seed)
    centre = plant.state_box.mean(axis=1)
    half = (plant.state_high - plant.state_low) / 2 * scale
    return rng.uniform(centre - half, centre + half, size=(n, plant.nx))


def test_architecture_and_spec_round_trip(plant):
    policy = Policy.from_plant(plant, hidden=(16, 8), activation="tanh")
    linears = [m for m in policy.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 16), (16, 8), (8, 2)]
    assert isinstance(policy.net[1], torch.nn.Tanh)
    assert PolicySpec.from_json(policy.spec.to_json()) == policy.spec
    assert Policy.from_plant(plant).spec.hidden == (512, 512)
    with pytest.raises(AmpcError, match="activation"):
        Policy.from_plant(plant, activation="sigmoidish")


def test_normalisation_helpers(plant):
    policy = Policy.from_plant(plant, hidden=(8,))
    u = np.array([[-10.0, 10.0], [0.0, 5.0]])
    z = policy.normalise_controls(u)
    assert np.allclose(z, [[-1.0, 1.0], [0.0, 0.5]])
    assert np.allclose(policy.denormalise_controls(z), u)
    assert torch.allclose(policy.normalise_controls(torch.tensor(u, dtype=torch.float32)),
                          torch.tensor(z, dtype=torch.float32))
    assert np.allclose(policy.normalise_states(plant.state_box.T), [[-1] * 4, [1] * 4])


def test_act_shapes_and_seeded_init(plant):
    a = Policy.from_plant(plant, hidden=(8,), seed=3)
    b = Policy.from_plant(plant, hidden=(8,), seed=3)
    x = _states(plant, 5)
    ua = a.act(x)
    assert ua.shape == (5, 2) and ua.dtype == np.float64
    assert np.array_equal(ua, b.act(x))
    assert a.act(x[0]).shape == (2,)
    with pytest.raises(DataError):
        a.act(np.zeros((3, 5)))


def test_saturation_far_outside_the_box(plant):
    policy = Policy.from_plant(plant, hidden=(32, 32))
    with torch.no_grad():  # make the raw output large so that saturation is exercised
        policy.net[-1].weight.mul_(1e3)
    u = policy.act(_states(plant, 2000, scale=100.0))
    low, high = plant.u_low, plant.u_high
    assert np.all(u >= low) and np.all(u <= high)
    assert np.any(u == low) and np.any(u == high)
    raw = policy(torch.tensor(_states(plant, 2000, scale=100.0), dtype=torch.float32))
    assert torch.all(raw >= policy.control_low) and torch.all(raw <= policy.control_high)


def test_onnx_matches_torch(plant, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    policy = Policy.from_plant(plant, hidden=(512, 512))
    save_policy(policy, tmp_path)
    session = ort.InferenceSession(str(tmp_path / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["state"]
    assert [o.name for o in session.get_outputs()] == ["control"]
    x = _states(plant, 1000, scale=1.5, seed=1).astype(np.float32)
    (u_onnx,) = session.run(["control"], {"state": x})
    with torch.no_grad():
        u_torch = policy(torch.from_numpy(x)).numpy()
    assert u_onnx.shape == (1000, 2) and u_onnx.dtype == np.float32
    np.testing.assert_allclose(u_onnx, u_torch, atol=1e-5, rtol=0)
    # the export saturates too
    (u_far,) = session.run(["control"], {"state": _states(plant, 500, scale=100.0).astype(np.float32)})
    assert np.all(u_far >= plant.u_low.astype(np.float32)) and np.all(u_far <= plant.u_high.astype(np.float32))


def test_save_load_round_trip(plant, tmp_path):
    policy = Policy.from_plant(plant, hidden=(16, 16), seed=5)
    save_policy(policy, tmp_path / "p", extra={"training_data_hash": "abc123"})
    sidecar = read_sidecar(tmp_path / "p")
    assert sidecar["training_data_hash"] == "abc123"
    assert sidecar["parameter_count"] == policy.parameter_count()
    assert len(sidecar["weights"]["sha256"]) == 64
    loaded = load_policy(tmp_path / "p")
    assert loaded.spec == policy.spec
    x = _states(plant, 100, scale=2.0)
    assert np.array_equal(loaded.act(x), policy.act(x))
    with pytest.raises(AmpcError, match="reserved"):
        save_policy(policy, tmp_path / "q", extra={"spec": 1})


def test_tampered_weights_are_refused(plant, tmp_path):
    save_policy(Policy.from_plant(plant, hidden=(16,)), tmp_path)
    path = tmp_path / "policy.safetensors"
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="sha256"):
        load_policy(tmp_path)


def test_sidecar_disagreeing_with_weights_is_refused(plant, tmp_path):
    """The weights-against-spec checks (what a format-1 sidecar, which has no digest, relies on)."""
    save_policy(Policy.from_plant(plant, hidden=(16,)), tmp_path)
    sidecar_path = tmp_path / "policy.json"
    original = json.loads(sidecar_path.read_text())
    original["format_version"] = 1
    del original["digest"]

    sidecar = json.loads(json.dumps(original))
    sidecar["spec"]["hidden"] = [32]
    sidecar_path.write_text(json.dumps(sidecar))
    with pytest.raises(DataError, match="shape"):
        load_policy(tmp_path)

    sidecar = json.loads(json.dumps(original))
    sidecar["spec"]["state_box"][0] = [-3.0, 3.0]
    sidecar_path.write_text(json.dumps(sidecar))
    with pytest.raises(DataError, match="normalisation"):
        load_policy(tmp_path)


def test_missing_files_are_refused(plant, tmp_path):
    with pytest.raises(DataError, match="sidecar"):
        load_policy(tmp_path)
    save_policy(Policy.from_plant(plant, hidden=(8,)), tmp_path)
    (tmp_path / "policy.safetensors").unlink()
    with pytest.raises(DataError, match="missing"):
        load_policy(tmp_path)
