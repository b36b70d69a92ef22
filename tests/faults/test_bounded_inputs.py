"""Bounded inputs (issue "Trust under faults, second round", item 3): sizes checked before any work."""

from __future__ import annotations

import resource
import time

import pytest

from ampc.errors import AmpcError, DataError
from tests.inprocess import run_ampc


def test_a_huge_hidden_is_refused_at_config_load_before_d0(tmp_path):
    (tmp_path / "big.toml").write_text("learner = \"dagger\"\n[policy]\nhidden = [1e6, 1e6]\n")
    from ampc.run.config import load_config

    with pytest.raises(AmpcError, match=r"policy: hidden = \[1000000, 1000000\] makes a network of 1e\+12 weights"):
        load_config(tmp_path / "big.toml")
    start = time.perf_counter()
    code, out, err = run_ampc("dagger", "--config", "big.toml", "--out", "run", cwd=tmp_path)
    assert code != 0 and "more than the maximum" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "data").exists()  # no D0 collected
    assert time.perf_counter() - start < 30


def test_a_policy_spec_beyond_the_maximum_is_refused():
    from ampc.policy.spec import PolicySpec

    with pytest.raises(AmpcError, match="more than the maximum"):
        PolicySpec(plant="p", state_names=("a",), control_names=("u",), state_box=[[-1, 1]],
                   control_bounds=[[-1, 1]], hidden=(100_000, 1000))


def test_episode_counts_and_horizons_beyond_their_maximum_are_one_line(tmp_path):
    from ampc.learners.config import DataConfig
    from ampc.ocp.config import OCPConfig

    with pytest.raises(AmpcError, match="episodes x steps = 1e\\+10 is more than the maximum"):
        DataConfig(episodes=10**7, steps=1000)
    with pytest.raises(AmpcError, match="horizon = 1000000 is more than the maximum"):
        OCPConfig(horizon=10**6)
    code, out, err = run_ampc("collect", "--plant", "double_integrator", "--episodes", str(10**12), "--steps", "10",
                              "--out", "d", "--quiet", cwd=tmp_path)
    assert code != 0 and "episodes = 1e+12 is more than the maximum" in err and "Traceback" not in err


def test_a_manifest_of_10_million_chunk_entries_is_refused_in_bounded_memory(tmp_path):
    from ampc.data import read_manifest

    folder = tmp_path / "d"
    folder.mkdir()
    entry = '"c%08d": {"rows": 1, "failed": 0, "rows_digest": "00", "bytes": 1, "sha256": "00"}'
    with open(folder / "manifest.json", "w") as fh:  # ~850 MB, written in pieces
        fh.write('{"format": "x", "chunks": {')
        block = ", ".join(entry % i for i in range(10_000))
        for k in range(1000):
            fh.write(("" if k == 0 else ", ") + block.replace('"c0', f'"k{k:04d}c0'))
        fh.write("}}")
    try:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        start = time.perf_counter()
        with pytest.raises(DataError, match=r"manifest.json is \d+\.\d MiB, more than the 64 MiB"):
            read_manifest(folder)
        assert time.perf_counter() - start < 5
        assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # kB: nothing of it was read
    finally:
        (folder / "manifest.json").unlink()  # ~850 MB: not kept among pytest's last temporary folders


def test_evaluation_and_dagger_episode_counts_are_bounded_at_config_load():
    from ampc.evaluate.config import EvaluationConfig
    from ampc.learners.dagger import DaggerConfig

    with pytest.raises(AmpcError, match="evaluation: episodes x steps"):
        EvaluationConfig(episodes_inside=10**8, steps=250)
    with pytest.raises(AmpcError, match=r"dagger \(all iterations\): episodes = 1e\+10 is more than the maximum"):
        DaggerConfig(iterations=10**6, episodes_per_iteration=10**4)
