"""Smoke test of ``benchmarks/teacher_build.py`` on the bicycle (N = 10, 3 states, a cold cache in
a fresh process): the row is measured and written, and both passes give the same labels."""

import json

import pytest

from ampc.teacher import jit as teacher_jit


@pytest.mark.slow
@pytest.mark.skipif(teacher_jit.find_compiler() is None, reason="no C compiler")
def test_teacher_build_quick_run_writes_its_row(tmp_path, capsys):
    from benchmarks import teacher_build

    assert teacher_build.main(["--quick", "--samples", "3", "--results-dir", str(tmp_path)]) == 0
    saved = json.loads((tmp_path / "teacher_build.json").read_text())
    (row,) = saved["rows"]
    assert (row["system"], row["horizon"], row["samples"]) == ("bicycle", 10, 3)
    assert row["compiled"] and row["identical"] and row["success"] == 1.0
    assert 0 < row["ready_s"] <= row["first_label_s"] <= row["compiled_s"]
    assert row["libraries_compiled"] == 5 and row["source_mb"] > 0 and row["compile_cpu_s"] > 0
    assert row["label_after_s"]["n"] == 3
    assert "first label" in capsys.readouterr().out
