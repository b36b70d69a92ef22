"""Smoke test of ``benchmarks/sensitivity.py`` at a tiny size: the fast and the previous
sensitivity agree on every label it times (no timing is checked)."""

import json


def test_sensitivity_benchmark_small_run_agrees_with_the_reference(tmp_path):
    from benchmarks import sensitivity

    assert sensitivity.main(["--episodes", "2", "--steps", "5", "--random", "10", "--results-dir",
                             str(tmp_path)]) == 0
    saved = json.loads((tmp_path / "sensitivity.json").read_text())
    assert set(saved["sets"]) == {"closed-loop", "inside", "outside"}
    for name, s in saved["sets"].items():
        assert s["labels"] >= 8, name
        assert s["differing_flags_or_active_sets"] == 0, name
        assert s["max_relative_jacobian_difference"] <= 1e-9, name
        assert set(s["ms"]) == {"solve", "old", "new", "new, uncached"}
        assert all(t["median"] > 0 for t in s["ms"].values())
    assert saved["sets"]["closed-loop"]["cache_hits"] >= 1  # consecutive states share active sets
    assert saved["machine"]["load_average_at_start"] is not None
