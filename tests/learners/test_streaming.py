"""Training on a data set larger than the memory budget: streamed a row group at a time, with the
in-memory path's validation split row for row, deterministic for a seed, never holding the data set."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from ampc import jobs
from ampc.data import Dataset
from ampc.data.hashing import rows_digest
from ampc.errors import AmpcError
from ampc.learn import TrainConfig
from ampc.learn.config import in_memory_bytes, memory_budget_bytes
from ampc.learners.common import Split, fit, training_data
from ampc.learners.streaming import DatasetStream
from ampc.plants import load_plant
from ampc.policy import Policy
from ampc.teacher import CallableTeacher


def lqr_like(states):  # double_integrator: (p1, v1, p2, v2), two controls
    return np.clip(-0.5 * states[:, [0, 2]] - states[:, [1, 3]], -1, 1)


def _fail_some(ds: Dataset, key: str, rows: list[int]) -> None:
    """Mark rows of a chunk as failed solves, the manifest's hashes recomputed."""
    file = ds.path / "chunks" / f"{key}.parquet"
    table = pq.read_table(file)
    status = table.column("solver_status").to_pylist()
    for r in rows:
        status[r] = "ipopt:Infeasible_Problem_Detected"
    table = table.set_column(table.column_names.index("solver_status"), "solver_status", pa.array(status))
    pq.write_table(table, file, compression="zstd")
    data = file.read_bytes()
    manifest = json.loads((ds.path / "manifest.json").read_text())
    manifest["chunks"][key].update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest(),
                                   rows_digest=f"{rows_digest(table):064x}", failed=len(rows))
    (ds.path / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """40 rollouts of 25 steps in 10 chunks (iteration 0), and 300 states labelled without episode
    numbers in 3 chunks (iteration 1, split by row order), some solves failed."""
    plant = load_plant("double_integrator")
    teacher = CallableTeacher(plant, lqr_like)
    path = tmp_path_factory.mktemp("stream") / "d"
    with Dataset.create(path, plant, config={"job": "test"}) as ds:
        jobs.collect(teacher, ds, episodes=40, steps=25, region="inside", seed=0, chunk_episodes=4)
        states = np.random.default_rng(1).uniform(-1, 1, (300, plant.nx))
        jobs.label_into(teacher, ds, states, source="dagger", seed=0, iteration=1, key_prefix="dagger-it001",
                        chunk_size=100)
    ds = Dataset.open(path)
    _fail_some(ds, ds.chunk_keys("mpc_rollout")[-1], [0, 7, 24])  # episodes 36-39: validation
    _fail_some(ds, ds.chunk_keys("dagger")[2], [5, 99])  # rows 205 (training) and 299 (validation)
    return plant, Dataset.open(path)


def _rows(blocks):
    parts = list(blocks)
    return np.vstack([x for x, _ in parts]), np.vstack([u for _, u in parts])


def _sorted(x, u):
    both = np.hstack([x, u])
    return both[np.lexsort(both.T[::-1])]


@pytest.mark.parametrize("max_iteration", [None, 0])
def test_the_stream_holds_out_the_in_memory_split_row_for_row(collected, max_iteration):
    plant, ds = collected
    config = TrainConfig(epochs=1)
    split = training_data(ds, plant, dataclasses.replace(config, loading="memory"), 0.2, max_iteration=max_iteration)
    stream = training_data(ds, plant, dataclasses.replace(config, loading="stream"), 0.2, max_iteration=max_iteration)
    assert isinstance(split, Split) and isinstance(stream, DatasetStream)
    assert stream.sizes == split.sizes and split.sizes["validation"] > 0
    vx, vu = _rows(stream.validation_blocks())
    np.testing.assert_array_equal(vx, split.val_states)  # the same rows, in the same (chunk) order
    np.testing.assert_array_equal(vu, split.val_controls)
    tx, tu = _rows(stream.train_blocks(1))
    np.testing.assert_array_equal(_sorted(tx, tu), _sorted(split.train_states, split.train_controls))
    assert not np.array_equal(tx, split.train_states)  # an epoch reads the row groups in a shuffled order
    if max_iteration is None:  # the rows without episodes are split by order: the last 20% of their group
        assert len(vx) == 8 * 25 - 3 + 60 - 1  # and the last 8 of the 40 episodes; failed solves in neither


def test_a_data_set_above_the_budget_is_streamed_deterministically_and_never_held(collected, tmp_path):
    plant, ds = collected
    groups = ds.row_groups()
    need = in_memory_bytes(ds.rows, sum(g.bytes for g in groups), plant.nx + plant.nu)
    config = TrainConfig(epochs=2, batch_size=32, shuffle_buffer=96, memory_budget=need / 4)
    assert memory_budget_bytes(config) < need  # the in-memory path would exceed the budget

    def run(seed, log):
        cfg = dataclasses.replace(config, seed=seed)
        data = training_data(ds, plant, cfg, 0.2)
        policy = Policy.from_plant(plant, hidden=(16,), seed=0)
        result = fit(policy, data, cfg, log_path=log, progress=False)
        return result, torch.cat([p.detach().flatten() for p in policy.parameters()]), data

    first, w1, data = run(0, tmp_path / "a.csv")
    again, w2, _ = run(0, tmp_path / "b.csv")
    other, w3, _ = run(1, tmp_path / "c.csv")
    assert first.loading == "stream" and isinstance(data, DatasetStream)
    assert torch.equal(w1, w2)
    assert [r["train_loss"] for r in first.history] == [r["train_loss"] for r in again.history]
    assert first.val_loss == again.val_loss and not torch.equal(w1, w3)
    largest = max(g.rows for g in groups)
    assert first.peak_rows <= config.shuffle_buffer + largest < data.train_rows / 2  # never the whole data set
    with open(tmp_path / "a.csv") as f:
        assert {row["loading"] for row in csv.DictReader(f)} == {"stream"}


def test_the_streamed_validation_loss_is_the_exact_mse_of_the_held_out_rows(collected):
    plant, ds = collected
    config = TrainConfig(epochs=1, batch_size=64, loading="stream")
    policy = Policy.from_plant(plant, hidden=(16,), seed=0)
    result = fit(policy, training_data(ds, plant, config, 0.2), config, log_path=None, progress=False)
    split = training_data(ds, plant, dataclasses.replace(config, loading="memory"), 0.2)
    with torch.no_grad():
        out = policy.forward_normalised(torch.as_tensor(policy.normalise_states(split.val_states), dtype=torch.float32))
        target = torch.as_tensor(policy.normalise_controls(split.val_controls), dtype=torch.float32)
        mse = float((out.double() - target.double()).pow(2).mean())
    assert result.val_loss == pytest.approx(mse, rel=1e-6)


def test_a_data_set_within_the_budget_stays_in_memory(collected, tmp_path):
    plant, ds = collected
    config = TrainConfig(epochs=1)  # half the available memory: far above these 1300 rows
    data = training_data(ds, plant, config, 0.2)
    result = fit(Policy.from_plant(plant, hidden=(8,), seed=0), data, config, log_path=tmp_path / "l.csv",
                 progress=False)
    assert isinstance(data, Split) and result.loading == "memory" and result.peak_rows == data.sizes["train"]
    with open(tmp_path / "l.csv") as f:
        assert [row["loading"] for row in csv.DictReader(f)] == ["memory"]


def test_the_jacobian_terms_are_refused_on_a_stream_with_what_to_do(collected):
    plant, ds = collected
    with pytest.raises(AmpcError, match="need the data set in memory.*loading = 'memory'"):
        training_data(ds, plant, TrainConfig(loading="stream", sobolev_weight=1.0), 0.2)


def test_the_budget_is_a_share_of_the_available_memory_or_bytes():
    assert memory_budget_bytes(TrainConfig(memory_budget=0.25), available=8_000_000_000) == 2_000_000_000
    assert memory_budget_bytes(TrainConfig(memory_budget=3e8), available=8_000_000_000) == 300_000_000
    assert memory_budget_bytes(TrainConfig()) > 0  # half of what this machine has free
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(AmpcError, match="memory_budget must be a positive share"):
            TrainConfig(memory_budget=bad)
    with pytest.raises(AmpcError, match="loading must be one of auto, memory, stream"):
        TrainConfig(loading="disk")
