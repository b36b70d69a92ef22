"""Smoke tests of the scaling, peer and end-to-end benchmarks at tiny sizes (JSON into tmp_path).

They check the numbers the benchmarks rely on -- identical labels across executors, the do-mpc
sampler workaround keeping every sample, the per-part times read back -- not any timing.
"""

import importlib.util
import json
import os

import numpy as np
import pytest

needs_dompc = pytest.mark.skipif(importlib.util.find_spec("do_mpc") is None,
                                 reason="do-mpc is not installed (pip install -e '.[bench]')")


@pytest.mark.slow
def test_scaling_small_run_gives_identical_labels(tmp_path):
    from benchmarks import scaling

    res = scaling.main(["--states", "40", "--steps", "20", "--chunk", "15", "--no-ray", "--horizons", "10", "20",
                        "--horizon-states", "6", "--results-dir", str(tmp_path)])
    saved = json.loads((tmp_path / "scaling.json").read_text())
    runs = {(r["backend"], r["workers"]): r for r in saved["labels"]["runs"]}
    assert set(runs) == {("local", 1), ("local", 2)}
    assert runs[("local", 2)]["warmed_processes"] == 2 and runs[("local", 1)]["warmed_processes"] == 1
    for r in runs.values():
        assert {s["states"] for s in r["sets"].values()} == {40}
        assert r["end_to_end"]["states"] == 80
        assert r["startup_s"] > 0
    assert runs[("local", 1)]["sets"]["random"]["speedup_vs_local_1"] == pytest.approx(1.0)
    # a label depends on the state alone: every executor, and relabelling the visited states, agree
    assert all(v == 0.0 for d in saved["labels"]["max_abs_du_vs_first_executor"].values() for v in d.values())
    assert saved["labels"]["closed_loop_relabel_max_abs_du"] == 0.0
    configs = saved["horizon"]["configs"]
    assert set(configs) == {"fatrop N=10", "ipopt N=10", "fatrop N=20", "ipopt N=20"}
    assert all(c["wall_s"]["random"]["n"] == 3 and c["wall_s"]["closed-loop"]["n"] == 3 for c in configs.values())
    assert all(c["failures"] == 0 for c in configs.values())
    assert res["machine"]["cpu_count"] == os.cpu_count()


@pytest.mark.slow
@needs_dompc
def test_peer_small_run_keeps_every_dompc_sample(tmp_path):
    from benchmarks import peer

    res = peer.main(["--labels", "60", "--steps", "30", "--epochs", "1", "--nets", "default", "--eval-inside", "2",
                     "--eval-outside", "0", "--eval-steps", "15", "--workers", "1", "--results-dir", str(tmp_path)])
    saved = json.loads((tmp_path / "peer.json").read_text())
    assert saved["budget"] == 60
    # without peer's make_step wrapper, do-mpc 5.1.2's open-loop sampler keeps no sample and its
    # Trainer raises (KeyError 'x0'): the run would not get here
    for name in ("ampc BC", "ampc uniform", "do-mpc"):
        assert saved["sampling"][name]["labels"] == 60, name
        assert saved["sampling"][name]["failures"] == 0, name
    assert set(saved["training"]) == {"ampc BC", "ampc uniform", "do-mpc default"}
    assert np.isfinite(saved["training"]["do-mpc default"]["train_loss"])
    closed = saved["closed_loop"]
    assert set(closed) == {"MPC (ampc teacher)", "ampc BC", "ampc uniform", "do-mpc default"}
    assert closed["MPC (ampc teacher)"]["rmse_inside"] == 0.0
    assert closed["MPC (ampc teacher)"]["cost_ratio_inside"] == pytest.approx(1.0)
    assert closed["do-mpc default"]["metrics"]["policy"]["inside"]["episodes"] == 2
    assert res["dompc_version"] == "5.1.2"


@needs_dompc
def test_dompc_act_batches_like_single_states():
    """ApproxMPC.make_step on a batch, reshaped, equals it state by state (the evaluator steps batches)."""
    import torch

    from benchmarks.peer import dompc_act

    class Fake:
        def make_step(self, x):  # ApproxMPC returns (n * nu, 1), rows of u concatenated
            y = torch.tensor(x, dtype=torch.float32).reshape(-1, 4) @ torch.arange(8.0).reshape(4, 2)
            return y.numpy().reshape(-1, 1)

    act = dompc_act(Fake(), 2)
    x = np.random.default_rng(0).uniform(-1, 1, (5, 4))
    batch = act(x)
    assert batch.shape == (5, 2)
    np.testing.assert_allclose(batch, np.vstack([act(row[None, :]) for row in x]))


def test_end_to_end_reads_per_part_times(tmp_path, capsys):
    from benchmarks import end_to_end

    run = tmp_path / "repro"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({
        "scale": "full", "seeds": 3, "seconds": {"bc-400k": 94.5, "dagger-seed0": 134.6}, "total_seconds": 229.1,
        "learners": {"bc-400k": {"labels": 400000}, "dagger-seed0": {"labels": 150000}}}))
    res = end_to_end.main(["--no-demo", "--from", str(run), "--results-dir", str(tmp_path / "out")])
    (part,) = res["reproductions"]
    assert part["source"].startswith(f"read from {run}, produced at ")
    assert part["parts"] == {"bc-400k": {"wall_s": 94.5, "labels": 400000},
                             "dagger-seed0": {"wall_s": 134.6, "labels": 150000}}
    assert part["total_s"] == 229.1 and part["complete"] and res["commands"] == []
    assert json.loads((tmp_path / "out" / "end_to_end.json").read_text())["reproductions"][0]["scale"] == "full"
    assert "read from" in capsys.readouterr().out


def test_end_to_end_bad_from_is_one_line(tmp_path, capsys):
    from benchmarks import end_to_end

    (tmp_path / "summary.json").write_text(json.dumps({"scale": "full"}))
    for bad in (tmp_path / "missing", tmp_path):
        with pytest.raises(SystemExit) as exc:
            end_to_end.main(["--no-demo", "--from", str(bad), "--results-dir", str(tmp_path / "out")])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_suite_lists_the_new_benchmarks():
    from benchmarks.__main__ import SUITE

    assert {"benchmarks.scaling", "benchmarks.peer", "benchmarks.end_to_end"} <= set(SUITE)


@pytest.mark.slow
def test_training_stream_small_run_trains_both_paths_on_the_same_rows(tmp_path):
    from benchmarks import training_stream

    res = training_stream.main(["--episodes", "8", "--steps", "20", "--chunk-episodes", "2", "--epochs", "1",
                                "--seeds", "0", "--shuffle-buffer", "64", "--batch-size", "16",
                                "--results-dir", str(tmp_path)])
    saved = json.loads((tmp_path / "training_stream.json").read_text())
    assert [r["loading"] for r in saved["runs"]] == ["memory", "stream"]
    memory, stream = saved["runs"]
    assert memory["train_rows"] == stream["train_rows"] and memory["validation_rows"] == stream["validation_rows"]
    assert memory["peak_rows"] == memory["train_rows"]
    assert stream["peak_rows"] <= 64 + 40  # the buffer and one row group (2 episodes of 20 steps)
    assert set(res["stream_over_memory_steps_per_s"]) == {"0"}
