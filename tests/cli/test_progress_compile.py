"""The first build of an MPC compiles its functions (about a minute for a new plant): the progress
display says so before the first label, instead of a silent wait (issue 14, section 1)."""

import pyarrow.parquet as pq
from typer.testing import CliRunner

from ampc.cli import app


def _collect(tmp_path, monkeypatch, *extra):
    # what a user's terminal gets: rich draws its status line only on an interactive terminal
    monkeypatch.setenv("TTY_COMPATIBLE", "1")
    monkeypatch.setenv("TTY_INTERACTIVE", "1")
    out = tmp_path / f"d{len(extra)}"
    result = CliRunner().invoke(app, ["collect", "--plant", "double_integrator", "--episodes", "1", "--steps", "2",
                                      "--out", str(out), "--workers", "1", *extra])
    assert result.exit_code == 0, result.output
    assert pq.read_table(out / "chunks").num_rows == 2
    return result.stderr


def test_collect_says_that_the_first_build_compiles(tmp_path, monkeypatch):
    err = _collect(tmp_path, monkeypatch)
    assert "building the teacher" in err and "compiles its functions" in err, err
    assert "cached on disk" in err  # and that it is a one-time wait
    assert "compiles" not in _collect(tmp_path, monkeypatch, "--quiet")  # --quiet silences it
