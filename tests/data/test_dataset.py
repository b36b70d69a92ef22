import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ampc import jobs
from ampc.data import Dataset, sample_initial_states, table_hash
from ampc.errors import DataError
from ampc.teacher import MPCConfig, MPCTeacher


def test_sampling_regions(bicycle, rng):
    inside = sample_initial_states(bicycle, 500, "inside", rng)
    outside = sample_initial_states(bicycle, 500, "outside", rng)
    assert bicycle.in_box(inside).all()
    assert not bicycle.in_box(outside).any()
    assert bicycle.in_box(outside, scale=1.5).all()
    np.testing.assert_array_equal(sample_initial_states(bicycle, 9, "outside", np.random.default_rng(5)),
                                  sample_initial_states(bicycle, 9, "outside", np.random.default_rng(5)))



def test_outside_starts_keep_previous_controls_within_the_control_bounds(bicycle):
    """An input-rate plant's outside starts: the physical states leave B (up to 1.5 x B), the
    ``<control>_prev`` states stay within the control bounds and fill them."""
    augmented = bicycle.with_previous_control()
    assert augmented.state_names[4:] == ("u1_prev", "u2_prev")
    outside = sample_initial_states(augmented, 4000, "outside", np.random.default_rng(3))
    low, high = bicycle.u_low, bicycle.u_high
    assert np.all((outside[:, 4:] >= low) & (outside[:, 4:] <= high))
    span = high - low
    assert np.all(outside[:, 4:].min(axis=0) < low + 0.01 * span) and np.all(outside[:, 4:].max(axis=0) > high - 0.01 * span)
    assert not bicycle.in_box(outside[:, :4]).any() and bicycle.in_box(outside[:, :4], scale=1.5).all()
    assert np.all(np.abs(outside[:, :4] - bicycle.state_box.mean(axis=1)).max(axis=0)
                  > 1.45 * (bicycle.state_high - bicycle.state_low) / 2)
    inside = sample_initial_states(augmented, 500, "inside", np.random.default_rng(3))
    assert augmented.in_box(inside).all()

def test_round_trip_and_append(tmp_path, bicycle):
    ds = Dataset.create(tmp_path / "ds", bicycle, config={"job": "test"})
    jobs.collect(MPCTeacher.shared(bicycle, MPCConfig()), ds, episodes=3, steps=5, region="inside", seed=1, chunk_episodes=2)
    states, controls = ds.arrays()
    assert states.shape == (15, 4) and controls.shape == (15, 2)
    table = ds.table()
    assert table.column_names[:6] == ["y", "v", "theta", "gamma", "u1", "u2"]
    assert set(table.column("source").to_pylist()) == {"mpc_rollout"}
    assert table.column("episode").to_pylist() == [0] * 5 + [1] * 5 + [2] * 5
    assert table.column("step").to_pylist() == list(range(5)) * 3
    # rows are the closed loop: each next state is the plant step of the previous state and label
    np.testing.assert_allclose(bicycle.step(states[0:4], controls[0:4]), states[1:5], atol=1e-12)
    # reopen: same content, manifest intact
    again = Dataset.open(tmp_path / "ds")
    assert again.content_hash == ds.content_hash and again.rows == 15
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["counts"]["rows"] == 15 and manifest["versions"]["casadi"]
    assert manifest["config"] == {"job": "test"}
    # append a second source, as DAgger does
    extra = sample_initial_states(bicycle, 4, "outside", np.random.default_rng(2))
    writer = Dataset.create(tmp_path / "ds", bicycle, config={"job": "test"})  # a reader does not write
    jobs.label_into(MPCTeacher.shared(bicycle, MPCConfig()), writer, extra, source="dagger", seed=1, iteration=1,
                    key_prefix="dagger-it001")
    t2 = Dataset.open(tmp_path / "ds").table()
    assert t2.num_rows == 19
    assert sorted(set(zip(t2.column("source").to_pylist(), t2.column("iteration").to_pylist()))) == [("dagger", 1), ("mpc_rollout", 0)]


def test_other_config_is_refused(tmp_path, bicycle, double_integrator):
    Dataset.create(tmp_path / "ds", bicycle, config={"seed": 0})
    with pytest.raises(DataError, match="another configuration"):
        Dataset.create(tmp_path / "ds", bicycle, config={"seed": 1})
    with pytest.raises(DataError, match="another plant"):
        Dataset.create(tmp_path / "ds", double_integrator, config={"seed": 0})
    with pytest.raises(DataError, match="not an ampc data set"):
        Dataset.open(tmp_path)


def test_orphan_chunk_is_adopted_and_partial_file_ignored(tmp_path, bicycle):
    ds = Dataset.create(tmp_path / "ds", bicycle)
    jobs.collect(MPCTeacher.shared(bicycle, MPCConfig()), ds, episodes=2, steps=3, region="inside", seed=0, chunk_episodes=1)
    manifest_path = tmp_path / "ds" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    full_hash = manifest["content_hash"]
    # simulate a kill between writing a chunk and writing the manifest
    key = sorted(manifest["chunks"])[-1]
    del manifest["chunks"][key]
    manifest_path.write_text(json.dumps(manifest))
    (tmp_path / "ds" / "chunks" / ".half-written.parquet.abc.tmp").write_bytes(b"garbage")
    assert Dataset.open(tmp_path / "ds").rows == 3  # a reader adopts nothing
    again = Dataset.create(tmp_path / "ds", bicycle)  # a writer adopts the chunk of this data set
    assert again.rows == 6 and again.content_hash == full_hash
    assert not list((tmp_path / "ds" / "chunks").glob("*.tmp"))


def _run_collect(out: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ampc.cli", "collect", "--out", str(out), "--episodes", "12", "--steps", "40",
           "--seed", "3", "--chunk-episodes", "1", "--workers", "2", "--quiet", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def test_collect_killed_and_resumed_equals_uninterrupted(tmp_path):
    whole = _run_collect(tmp_path / "whole")
    assert whole.wait(timeout=300) == 0, whole.stderr.read().decode()
    part = _run_collect(tmp_path / "part")
    chunks = tmp_path / "part" / "chunks"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(chunks.glob("*.parquet"))) < 3:
        time.sleep(0.05)
    os.killpg(part.pid, signal.SIGKILL)  # the run and its workers, mid-way
    part.wait()
    written = len(list(chunks.glob("*.parquet")))
    assert 3 <= written < 12, f"kill came too late or too early ({written} chunks)"
    resumed = _run_collect(tmp_path / "part")
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read().decode()
    a, b = Dataset.open(tmp_path / "whole"), Dataset.open(tmp_path / "part")
    assert a.rows == b.rows == 12 * 40
    assert a.content_hash == b.content_hash
    ta, tb = a.table(), b.table()
    assert table_hash(ta) == table_hash(tb)
    assert ta.drop(["solve_time_s"]).equals(tb.drop(["solve_time_s"]))
    assert len(list(chunks.glob("*.parquet"))) == 12
