"""Bad states files (issue 14, section 2): refused with one line that names the row."""

import numpy as np
import pytest

from ampc.errors import DataError
from ampc.statesio import read_states


def test_huge_state_is_refused_naming_the_row(tmp_path, bicycle):
    path = tmp_path / "s.csv"
    path.write_text("y,v,theta,gamma\n0.1,1,0,0\n0.2,1e308,0,0\n")
    with pytest.raises(DataError, match=r"row 1: v = 1e\+308 is beyond 1e\+06 x the box") as exc:
        read_states(path, bicycle)
    assert "\n" not in str(exc.value)
    path.write_text("y,v,theta,gamma\n0.1,1,0,0\n0.2,1e3,0,0\n")  # far outside the box, but finite and sane
    assert read_states(path, bicycle).shape == (2, 4)


def test_non_finite_state_names_its_row_and_column(tmp_path, bicycle):
    path = tmp_path / "s.csv"
    path.write_text("y,v,theta,gamma\n0.1,1,0,0\n0.2,1,inf,0\n")
    with pytest.raises(DataError, match=r"NaN or inf .*row 1, theta = inf"):
        read_states(path, bicycle)


def test_default_plant_only_for_its_own_column_names(tmp_path, bicycle):
    other = tmp_path / "cartpole.csv"
    other.write_text("x,x_dot,phi,phi_dot\n0,0,0.1,0\n")
    with pytest.raises(DataError, match="not the states of the default plant 'bicycle'.*pass --plant"):
        read_states(other, bicycle, plant_given=False)
    npy = tmp_path / "s.npy"
    np.save(npy, np.zeros((3, 4)))
    with pytest.raises(DataError, match="pass --plant"):
        read_states(npy, bicycle, plant_given=False)
    assert read_states(npy, bicycle, plant_given=True).shape == (3, 4)
    own = tmp_path / "bicycle.csv"
    own.write_text("y,v,theta,gamma\n0.1,1,0,0\n")
    assert read_states(own, bicycle, plant_given=False).shape == (1, 4)


def test_output_that_is_a_folder_is_refused_before_any_work(tmp_path):
    from ampc.statesio import check_writable

    (tmp_path / "out.parquet").mkdir()
    with pytest.raises(DataError, match="is a folder"):
        check_writable(tmp_path / "out.parquet")
    check_writable(tmp_path / "new.parquet")
