"""Parameters in data sets: sampled with the states, stored as columns, ranges in the manifest."""

import json

import numpy as np
import pytest

from ampc.data import (Dataset, check_parameters, labelled_table, parameter_rng, sample_parameters, schema_for,
                       table_parameter_arrays)
from ampc.errors import DataError
from ampc.ocp import Parameter
from ampc.teacher import Labels

PARAMS = (Parameter("v_r", 0.5, 1.5, "m/s"), Parameter("L", 0.8, 1.2, "m"))


def _labels(n, nu=2, seed=0):
    u = np.random.default_rng(seed).normal(size=(n, nu))
    return Labels(controls=u, status=np.array(["ok"] * n), iterations=np.ones(n, dtype=int),
                  solve_time_s=np.zeros(n), solver=np.array(["ipopt"] * n), cost=np.zeros(n),
                  success=np.ones(n, dtype=bool))


def test_parameters_are_sampled_uniformly_in_range_and_seeded():
    a = sample_parameters(PARAMS, 5000, parameter_rng(3))
    b = sample_parameters(PARAMS, 5000, parameter_rng(3))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sample_parameters(PARAMS, 5000, parameter_rng(4)))
    low, high = np.array([0.5, 0.8]), np.array([1.5, 1.2])
    assert a.shape == (5000, 2) and np.all(a >= low) and np.all(a <= high)
    # uniform: mean in the middle, spread of a uniform distribution, both ends reached
    np.testing.assert_allclose(a.mean(axis=0), (low + high) / 2, atol=0.02 * (high - low).max())
    np.testing.assert_allclose(a.std(axis=0), (high - low) / np.sqrt(12), rtol=0.05)
    # the first rows do not depend on how many are drawn (a prefix of a larger collection)
    np.testing.assert_array_equal(sample_parameters(PARAMS, 10, parameter_rng(3)), a[:10])
    # none declared: (n, 0) and the generator untouched
    rng = np.random.default_rng(0)
    assert sample_parameters((), 4, rng).shape == (4, 0)
    assert rng.uniform() == np.random.default_rng(0).uniform()


def test_parameter_columns_and_manifest_round_trip(tmp_path, bicycle):
    names = [p.name for p in PARAMS]
    assert schema_for(bicycle, names).names[:8] == ["y", "v", "theta", "gamma", "v_r", "L", "u1", "u2"]
    assert schema_for(bicycle).names == schema_for(bicycle, ()).names  # without: as before
    x = np.random.default_rng(1).normal(size=(6, 4))
    p = sample_parameters(PARAMS, 6, parameter_rng(0))
    labels = _labels(6)
    ds = Dataset.create(tmp_path / "d", bicycle, parameters=PARAMS)
    ds.write_chunk("label-s00000000", labelled_table(bicycle, x, labels, source="label", seed=0, params=p,
                                                     parameter_names=names))
    ds.close()
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert manifest["parameters"] == [
        {"name": "v_r", "unit": "m/s", "low": 0.5, "high": 1.5, "nominal": 1.0},
        {"name": "L", "unit": "m", "low": 0.8, "high": 1.2, "nominal": 1.0}]
    back = Dataset.open(tmp_path / "d")
    assert back.parameter_names == names
    states, params, controls = back.parameter_arrays()
    np.testing.assert_array_equal(states, x)
    np.testing.assert_array_equal(params, p)
    np.testing.assert_array_equal(controls, labels.controls)
    two = back.arrays()  # the existing two-value return is unchanged
    assert len(two) == 2 and two[0].shape == (6, 4)
    s2, p2, u2 = table_parameter_arrays(back.table(), back.state_names, names, back.control_names)
    np.testing.assert_array_equal(p2, p)
    check_parameters(back, PARAMS)  # the same declaration passes


def test_a_data_set_without_parameters_has_no_parameter_record(tmp_path, bicycle):
    ds = Dataset.create(tmp_path / "d", bicycle)
    ds.close()
    assert "parameters" not in json.loads((tmp_path / "d" / "manifest.json").read_text())
    back = Dataset.open(tmp_path / "d")
    assert back.parameter_names == [] and back.parameter_arrays()[1].shape == (0, 0)


def test_a_data_set_whose_parameters_disagree_is_refused_in_one_line(tmp_path, bicycle):
    Dataset.create(tmp_path / "d", bicycle, parameters=PARAMS).close()
    cases = [
        ((Parameter("v_r", 0.5, 2.0),) + PARAMS[1:], r"parameter 'v_r' has the range \[0.5, 1.5\] in the data set "
                                                      r"but \[0.5, 2.0\] in the config"),
        (PARAMS[:1], "with parameters v_r, L, but the config declares v_r"),
        ((), "with parameters v_r, L, but the config declares none"),
    ]
    for declared, message in cases:
        with pytest.raises(DataError, match=message) as err:
            Dataset.create(tmp_path / "d", bicycle, parameters=declared)
        assert "\n" not in str(err.value)
        with pytest.raises(DataError, match=message):
            check_parameters(Dataset.open(tmp_path / "d"), declared)
    # a data set without parameters, asked for some
    Dataset.create(tmp_path / "plain", bicycle).close()
    with pytest.raises(DataError, match="with parameters none, but the config declares v_r, L"):
        Dataset.create(tmp_path / "plain", bicycle, parameters=PARAMS)


def test_rows_with_parameters_need_their_values(bicycle):
    with pytest.raises(DataError, match="need params"):
        labelled_table(bicycle, np.zeros((2, 4)), _labels(2), source="label", seed=0, parameter_names=["v_r"])
