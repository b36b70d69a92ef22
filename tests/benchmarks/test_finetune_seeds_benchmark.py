"""``benchmarks/finetune_seeds.py``: validations paired start by start with the MPC's, and
refused when they were not made on the same starts."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ampc.errors import AmpcError


def _validation(folder, failing, samples=10, seed=0, cost=None):
    folder.mkdir(parents=True)
    (folder / "validation.json").write_text(json.dumps({
        "plant": "bicycle", "region": "inside", "seed": seed, "samples": samples, "steps": 250,
        "successes": samples - len(failing), "success_rate": 1 - len(failing) / samples,
        "clopper_pearson_lower_bound": 0.5, "failures": {"left_envelope": len(failing)}}))
    cost = np.ones(samples) if cost is None else np.asarray(cost, dtype=float)
    pq.write_table(pa.table({"episode": pa.array(np.arange(samples), type=pa.int64()),
                             "success": pa.array([i not in failing for i in range(samples)]),
                             "cost": pa.array(cost)}), folder / "episodes.parquet")
    return folder


def test_pairs_each_start_with_the_mpcs(tmp_path):
    from benchmarks.finetune_seeds import region_row

    mpc = _validation(tmp_path / "mpc", {1, 2})
    row = region_row(_validation(tmp_path / "policy", {2, 5, 7}, cost=np.arange(1, 11)), mpc)
    assert (row["successes"], row["fails_where_mpc_succeeds"], row["succeeds_where_mpc_fails"]) == (7, 2, 1)
    assert row["cost_ratio"]["median"] == pytest.approx(5.5) and row["cost_ratio"]["sum"] == pytest.approx(5.5)
    assert region_row(mpc, mpc)["fails_where_mpc_succeeds"] == 0


def test_refuses_validations_of_other_starts_or_files_that_disagree(tmp_path):
    from benchmarks.finetune_seeds import region_row

    mpc = _validation(tmp_path / "mpc", {1})
    with pytest.raises(AmpcError, match="differ in seed"):
        region_row(_validation(tmp_path / "other-seed", {1}, seed=1), mpc)
    with pytest.raises(AmpcError, match="differ in samples"):
        region_row(_validation(tmp_path / "fewer", {1}, samples=5), mpc)
    broken = _validation(tmp_path / "broken", {1, 2})
    (broken / "validation.json").write_text((broken / "validation.json").read_text().replace('"successes": 8',
                                                                                          '"successes": 9'))
    with pytest.raises(AmpcError, match="does not match"):
        region_row(broken, mpc)
    (broken / "episodes.parquet").unlink()
    with pytest.raises(AmpcError, match="validate it again"):
        region_row(broken, mpc)


def test_the_markdown_table_has_a_row_per_controller(tmp_path):
    from benchmarks.finetune_seeds import markdown, region_row

    mpc = _validation(tmp_path / "mpc", {1})
    pol = _validation(tmp_path / "pol", {1, 2}, cost=np.full(10, 2.0))
    rows = {"mpc": {r: region_row(mpc, mpc) for r in ("inside", "outside")},
            "pol": {r: region_row(pol, mpc) for r in ("inside", "outside")}}
    lines = markdown(rows).splitlines()
    assert len(lines) == 4 and lines[3].startswith("| pol | 8 | 1 / 0 | 2.0000 / 2.0000 / 2.0000 |")
