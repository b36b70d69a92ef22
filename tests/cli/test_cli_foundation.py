import os
import stat
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.inprocess import run_ampc as ampc  # the command line in this process: no 4 s interpreter start per call


def ampc_subprocess(*args, cwd=None):
    proc = subprocess.run([sys.executable, "-m", "ampc.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=cwd)
    return proc.returncode, proc.stdout, proc.stderr


def one_line_error(rc, err, pattern):
    assert rc != 0
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert lines and lines[0].startswith("error:"), err
    assert pattern in " ".join(lines), err


def test_plants_lists_states_and_bounds():
    rc, out, _ = ampc("plants")
    assert rc == 0
    for word in ("bicycle", "double_integrator", "theta", "gamma", "u1", "-10"):
        assert word in out


def test_help_explains_every_option():
    for cmd in ("collect", "label"):
        rc, out, _ = ampc(cmd, "--help")
        assert rc == 0
        for opt in ("--plant", "--solver", "--workers", "--backend", "--out"):
            assert opt in out


def test_label_csv_parquet_npy(tmp_path, bicycle):
    states = np.array([[0.1, 0.2, 0.3, 0.4], [-1.0, 1.0, -0.5, 0.5], [2.5, -2.5, 1.2, -1.2]])
    pa_table = pa.table({n: states[:, j] for j, n in enumerate(bicycle.state_names)} | {"note": ["a", "b", "c"]})
    pq.write_table(pa_table, tmp_path / "s.parquet")
    np.save(tmp_path / "s.npy", states)
    (tmp_path / "s.csv").write_text("gamma,theta,v,y\n" + "\n".join(",".join(str(v) for v in row[::-1]) for row in states))
    results = []
    for name in ("s.parquet", "s.npy", "s.csv"):
        plant = ("--plant", "bicycle") if name.endswith(".npy") else ()  # an array has no column names
        rc, out, err = ampc("label", "--states", tmp_path / name, "--out", tmp_path / f"{name}.labels.parquet",
                            *plant, "--workers", "1", "--quiet")
        assert rc == 0, err
        table = pq.read_table(tmp_path / f"{name}.labels.parquet")
        for col in ("y", "v", "theta", "gamma", "u1", "u2", "solver_status", "solver_iterations", "solve_time_s"):
            assert col in table.column_names
        assert table.column("solver_status").to_pylist() == ["ok"] * 3
        results.append(np.column_stack([table.column("u1").to_numpy(), table.column("u2").to_numpy()]))
        np.testing.assert_array_equal(np.column_stack([table.column(n).to_numpy() for n in bicycle.state_names]), states)
        assert not (tmp_path / f"{name}.labels.parquet.parts").exists()
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0], results[2])
    from ampc.teacher import MPCTeacher

    np.testing.assert_array_equal(results[0], MPCTeacher(bicycle).label(states).controls)


def test_label_refuses_a_bare_array_without_a_plant_and_an_existing_output(tmp_path):
    np.save(tmp_path / "s.npy", np.zeros((2, 4)))
    one_line_error(*_rc_err(ampc("label", "--states", tmp_path / "s.npy", "--out", tmp_path / "o.parquet")),
                   "pass --plant")
    assert not (tmp_path / "o.parquet.parts").exists()
    (tmp_path / "o.parquet").write_bytes(b"x")
    one_line_error(*_rc_err(ampc("label", "--states", tmp_path / "s.npy", "--plant", "bicycle", "--out",
                                 tmp_path / "o.parquet")), "exists")
    assert (tmp_path / "o.parquet").read_bytes() == b"x"


def test_unknown_plant(tmp_path):
    one_line_error(*_rc_err(ampc("collect", "--plant", "unicycle", "--out", tmp_path / "d", "--episodes", "1")), "unknown plant")
    one_line_error(*_rc_err(ampc("label", "--plant", "nomodule_xyz:f", "--states", "x.csv", "--out", tmp_path / "o.parquet")),
                   "cannot import")


@pytest.mark.parametrize("content, suffix, pattern", [
    (None, ".csv", "does not exist"),
    ("y,v,theta\n1,2,3\n", ".csv", "pass --plant"),  # not the default plant's columns
    ("y,v,theta,gamma\n1,2,nan,0\n", ".csv", "NaN or inf"),
    ("y,v,theta,gamma\n1,2,inf,0\n", ".csv", "NaN or inf"),
    ("y,v,theta,gamma\n1,2,x,0\n", ".csv", "numeric"),
    ("\x00\x01garbage", ".parquet", "cannot read states file"),
    ("a,b\n", ".txt", "unsupported states file type"),
])
def test_bad_states_files(tmp_path, content, suffix, pattern):
    path = tmp_path / f"states{suffix}"
    if content is not None:
        path.write_text(content)
    rc, _, err = ampc("label", "--states", path, "--out", tmp_path / "o.parquet", "--quiet")
    one_line_error(rc, err, pattern)
    assert not (tmp_path / "o.parquet").exists()


def test_npy_of_wrong_shape_and_pickled_npy_are_refused(tmp_path):
    np.save(tmp_path / "wrong.npy", np.zeros((3, 5)))
    one_line_error(*_rc_err(ampc("label", "--states", tmp_path / "wrong.npy", "--plant", "bicycle", "--out", tmp_path / "o.parquet")), "shape")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    one_line_error(*_rc_err(ampc("label", "--states", tmp_path / "obj.npy", "--plant", "bicycle", "--out", tmp_path / "o.parquet")), "cannot read")


def _rc_err(result):
    return result[0], result[2]


def test_unwritable_output(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    np.save(tmp_path / "s.npy", np.zeros((2, 4)))
    one_line_error(*_rc_err(ampc("label", "--states", tmp_path / "s.npy", "--plant", "bicycle", "--out", blocker / "o.parquet")), "cannot write")
    one_line_error(*_rc_err(ampc("collect", "--out", blocker / "ds", "--episodes", "1", "--steps", "2")), "cannot write")
    one_line_error(*_rc_err(ampc("collect", "--out", blocker, "--episodes", "1", "--steps", "2")), "not a directory")


def test_failed_solves_are_kept_and_exit_non_zero(tmp_path):
    np.save(tmp_path / "s.npy", np.array([[1.9, 1.9, 0.9, 0.9], [0.0, 0.0, 0.0, 0.0]]))
    out = tmp_path / "o.parquet"
    # --no-jit: two solves, and --max-iter is in the compiled library's key (a compile of its own)
    rc, _, err = ampc("label", "--states", tmp_path / "s.npy", "--plant", "bicycle", "--out", out, "--max-iter", "1",
                      "--fallback", "none", "--no-jit", "--quiet")
    one_line_error(rc, err, "of 2 MPC solves failed")
    table = pq.read_table(out)
    status = table.column("solver_status").to_pylist()
    assert len(status) == 2 and status[0].startswith("fatrop:")  # recorded with its status, not replaced
    assert table.column("solver_iterations").to_pylist()[0] >= 1
    rc, _, err = ampc("label", "--states", tmp_path / "s.npy", "--plant", "bicycle", "--out", tmp_path / "o2.parquet",
                      "--max-iter", "1", "--fallback", "none", "--allow-failures", "--no-jit", "--quiet")
    assert rc == 0, err


def test_bad_options_are_one_line_errors(tmp_path):
    one_line_error(*_rc_err(ampc("collect", "--out", tmp_path / "d", "--region", "everywhere")), "unknown region")
    one_line_error(*_rc_err(ampc("collect", "--out", tmp_path / "d", "--solver", "magic")), "unknown solver")
    one_line_error(*_rc_err(ampc("collect", "--out", tmp_path / "d", "--backend", "slurm", "--episodes", "1")), "unknown backend")
    rc, _, err = ampc("collect", "--out", tmp_path / "d", "--episodes", "0")
    assert rc != 0 and "Traceback" not in err


def test_resume_with_other_options_is_refused(tmp_path):
    rc, _, err = ampc("collect", "--out", tmp_path / "d", "--episodes", "1", "--steps", "3", "--quiet")
    assert rc == 0, err
    one_line_error(*_rc_err(ampc("collect", "--out", tmp_path / "d", "--episodes", "1", "--steps", "4")), "another configuration")
    assert (tmp_path / "d" / "manifest.json").exists()


def test_user_plant_through_the_cli(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    # a new interpreter in the repository root (the module resolves from the current directory); --no-jit: the
    # 40 labels take less than compiling a new plant's MPC (~90 s, cold in CI), which other tests cover
    rc, out, err = ampc_subprocess("collect", "--plant", "examples.pendulum_cart:make_plant", "--out", tmp_path / "cart",
                                   "--episodes", "2", "--steps", "20", "--workers", "1", "--no-jit", "--quiet", cwd=root)
    assert rc == 0, err
    table = pq.read_table(tmp_path / "cart" / "chunks")
    assert "force" in table.column_names and table.num_rows == 40


def test_a_stale_parts_folder_of_another_input_is_named_with_what_to_do(tmp_path, bicycle):
    from ampc.data import Dataset

    Dataset.create(tmp_path / "o.parquet.parts", bicycle, config={"job": "label", "states_sha256": "another"}).close()
    (tmp_path / "s.csv").write_text("y,v,theta,gamma\n0.1,0.2,0.3,0.4\n")
    rc, _, err = ampc("label", "--states", tmp_path / "s.csv", "--out", tmp_path / "o.parquet", "--quiet")
    one_line_error(rc, err, "partial labels of another labelling")
    assert "delete" in err and (tmp_path / "o.parquet.parts" / "manifest.json").is_file()  # nothing lost


@pytest.mark.parametrize("args", [("dagger", "--set", "train.device=cuda"), ("train", "--set", "train.device=cuda:0"),
                                  ("train", "--config", "gpu.toml")])
def test_cuda_asked_for_where_there_is_none_is_one_line_before_any_work(tmp_path, monkeypatch, args):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on a machine without a GPU
    (tmp_path / "gpu.toml").write_text('[train]\ndevice = "cuda"\n')
    rc, _, err = ampc(*args, "--out", "run", cwd=tmp_path)
    assert rc == 2
    one_line_error(rc, err, "CUDA is not available here; set [train] device = 'cpu' or 'auto'")
    assert [p.name for p in tmp_path.iterdir()] == ["gpu.toml"]  # refused before any data or run folder
