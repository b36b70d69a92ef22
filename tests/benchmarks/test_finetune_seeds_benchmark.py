"""``benchmarks/finetune_seeds.py``: validations paired start by start with the MPC's, and
refused when they were not made on the same starts."""

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest


def _validation(folder, failing, samples=10, seed=0):
    folder.mkdir(parents=True)
    (folder / "validation.json").write_text(json.dumps({
        "plant": "bicycle", "region": "inside", "seed": seed, "samples": samples, "steps": 250,
        "successes": samples - len(failing), "success_rate": 1 - len(failing) / samples,
        "clopper_pearson_lower_bound": 0.5, "failures": {"left_envelope": len(failing)}}))
    if failing:
        pq.write_table(pa.table({"episode": pa.array(sorted(failing), type=pa.int64())}),
                       folder / "failing_states.parquet")
    return folder


def test_pairs_each_start_with_the_mpcs(tmp_path):
    from benchmarks.finetune_seeds import region_row

    mpc = _validation(tmp_path / "mpc", {1, 2})
    row = region_row(_validation(tmp_path / "policy", {2, 5, 7}), mpc)
    assert (row["successes"], row["fails_where_mpc_succeeds"], row["succeeds_where_mpc_fails"]) == (7, 2, 1)
    assert region_row(mpc, mpc)["fails_where_mpc_succeeds"] == 0


def test_refuses_validations_of_other_starts(tmp_path):
    from benchmarks.finetune_seeds import ValidationMismatch, region_row

    mpc = _validation(tmp_path / "mpc", {1})
    with pytest.raises(ValidationMismatch, match="differ in seed"):
        region_row(_validation(tmp_path / "other-seed", {1}, seed=1), mpc)
    with pytest.raises(ValidationMismatch, match="differ in samples"):
        region_row(_validation(tmp_path / "fewer", {1}, samples=5), mpc)
