"""Tests of ampc.learn: the one trainer."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from ampc.errors import AmpcError, DataError
from ampc.learn import LOG_COLUMNS, TrainConfig, train
from ampc.plants import load_plant
from ampc.policy import Policy


@pytest.fixture(scope="module")
def plant():
    return load_plant("bicycle")


@pytest.fixture(scope="module")
def data(plant):
    """A linear feedback u = -K x, clipped to the control bounds, on random box states."""
    rng = np.random.default_rng(0)
    x = rng.uniform(plant.state_low, plant.state_high, size=(4000, plant.nx))
    k = np.array([[3.0, 1.0, 4.0, 0.5], [-1.0, 5.0, 2.0, 9.0]])
    return x, np.clip(-x @ k.T, plant.u_low, plant.u_high)


def test_loss_falls(plant, data):
    policy = Policy.from_plant(plant, hidden=(64, 64))
    result = train(policy, *data, TrainConfig(epochs=6, batch_size=64, learning_rate=3e-3),
                   progress=False)
    losses = [row["train_loss"] for row in result.history]
    assert len(losses) == 6 and losses[-1] < 0.2 * losses[0]
    assert result.val_loss is not None and result.val_loss < result.history[0]["val_loss"]
    assert result.train_loss == losses[-1] and result.seconds > 0
    assert not policy.training


def test_same_seed_gives_identical_weights(plant, data):
    config = TrainConfig(epochs=2, batch_size=128, seed=7)
    runs = []
    for _ in range(2):
        policy = Policy.from_plant(plant, hidden=(32, 32), seed=1)
        train(policy, *data, config, progress=False)
        runs.append(policy.state_dict())
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    other = Policy.from_plant(plant, hidden=(32, 32), seed=1)
    train(other, *data, TrainConfig(epochs=2, batch_size=128, seed=8), progress=False)
    assert not torch.equal(other.state_dict()["net.0.weight"], runs[0]["net.0.weight"])


def test_log_csv_has_one_row_per_epoch(plant, data, tmp_path):
    log = tmp_path / "logs" / "train_log.csv"
    policy = Policy.from_plant(plant, hidden=(16,))
    train(policy, *data, TrainConfig(epochs=3, lr_schedule="step"), log_path=log, progress=True)
    with open(log, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(LOG_COLUMNS)
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    assert all(float(r["train_loss"]) > 0 and float(r["val_loss"]) > 0 for r in rows)
    assert float(rows[-1]["lr"]) < float(rows[0]["lr"])


@pytest.mark.parametrize("schedule", ["constant", "cosine", "step"])
def test_schedules_and_explicit_validation(plant, data, schedule):
    x, u = data
    policy = Policy.from_plant(plant, hidden=(16,))
    result = train(policy, x[:3000], u[:3000], TrainConfig(epochs=2, lr_schedule=schedule),
                   validation=(x[3000:], u[3000:]), progress=False)
    lrs = [row["lr"] for row in result.history]
    if schedule == "constant":
        assert lrs == [1e-3, 1e-3]
    else:
        assert lrs[-1] < lrs[0]
    assert np.isfinite(result.val_loss)


def test_fine_tuning_continues_from_the_given_weights(plant, data):
    policy = Policy.from_plant(plant, hidden=(32,))
    first = train(policy, *data, TrainConfig(epochs=3), progress=False)
    again = train(policy, *data, TrainConfig(epochs=1, learning_rate=1e-4), progress=False)
    assert again.history[0]["train_loss"] < first.history[0]["train_loss"]


def test_no_validation(plant, data):
    policy = Policy.from_plant(plant, hidden=(8,))
    result = train(policy, *data, TrainConfig(epochs=1, validation_fraction=0.0), progress=False)
    assert result.val_loss is None


def test_bad_inputs_are_refused(plant, data):
    x, u = data
    policy = Policy.from_plant(plant, hidden=(8,))
    with pytest.raises(DataError, match="shape"):
        train(policy, x[:, :3], u, progress=False)
    with pytest.raises(DataError, match="controls"):
        train(policy, x, u[:10], progress=False)
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(DataError, match="finite"):
        train(policy, bad, u, progress=False)
    with pytest.raises(AmpcError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(AmpcError, match="loss must be one of mse, l1, huber"):
        TrainConfig(loss="mae")
    with pytest.raises(AmpcError, match="huber_delta"):
        TrainConfig(loss="huber", huber_delta=0.0)
    with pytest.raises(AmpcError, match="device"):
        train(policy, x, u, TrainConfig(device="tpu"), progress=False)


def test_absolute_and_huber_losses_pick_a_branch_where_the_mse_averages(plant):
    """Two manoeuvres for the same states (70% u0 = +8, 30% u0 = -8 of a range of +-10): the MSE
    learns their mean (+3.2), a control that does neither; L1 and Huber learn the majority's."""
    rng = np.random.default_rng(0)
    x = rng.uniform(plant.state_low, plant.state_high, size=(3000, plant.nx))
    u = np.zeros((3000, plant.nu))
    u[:, 0] = np.where(rng.random(3000) < 0.7, 8.0, -8.0)
    probe = rng.uniform(0.5 * plant.state_low, 0.5 * plant.state_high, size=(200, plant.nx))
    learned = {}
    for loss in ("mse", "l1", "huber"):
        policy = Policy.from_plant(plant, hidden=(32,))
        train(policy, x, u, TrainConfig(epochs=8, batch_size=64, learning_rate=3e-3, loss=loss), progress=False)
        learned[loss] = float(np.median(policy.act(probe)[:, 0]))
    assert abs(learned["mse"] - 3.2) < 1.0
    assert learned["l1"] > 7.0 and learned["huber"] > 6.5


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_asked_but_missing(plant, data):
    policy = Policy.from_plant(plant, hidden=(8,))
    with pytest.raises(AmpcError, match="CUDA is not available"):
        train(policy, *data, TrainConfig(device="cuda"), progress=False)


def test_auto_picks_cuda_where_torch_finds_it_else_the_cpu(monkeypatch):
    import torch

    from ampc.learn import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(AmpcError, match="device must be 'cpu', 'cuda', 'cuda:N' or 'auto'"):
        TrainConfig(device="gpu")
