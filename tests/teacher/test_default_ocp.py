"""SPEC section 2's default OCP gives the same labels as the teacher before the OCP was
generalised (commit ade70ed), to 1e-9, on stored inside and outside bicycle states."""

from pathlib import Path

import numpy as np
import pytest

from ampc.ocp import OCP
from ampc.teacher import MPCConfig, MPCTeacher

DATA = Path(__file__).parent / "data" / "default_labels.npz"
CONFIGS = {"fatrop": {}, "ipopt": {"solver": "ipopt", "fallback": None}}


@pytest.fixture(scope="module")
def stored():
    with np.load(DATA, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("built_from", ["plant", "ocp"])
def test_default_ocp_labels_equal_the_stored_ones(bicycle, stored, name, built_from):
    config = MPCConfig(**CONFIGS[name])
    problem = bicycle if built_from == "plant" else OCP(bicycle)
    teacher = MPCTeacher(problem, config)
    states = stored["states"]
    assert len(states) == 40 and (~bicycle.in_box(states)).sum() == 20
    sols = [teacher.solve(x) for x in states]
    np.testing.assert_allclose([s.control for s in sols], stored[f"{name}_controls"], atol=1e-9, rtol=0)
    np.testing.assert_allclose([s.states[1] for s in sols], stored[f"{name}_first_states"], atol=1e-9, rtol=0)
    np.testing.assert_allclose([s.cost for s in sols], stored[f"{name}_cost"], rtol=1e-9, atol=1e-9)
    assert [s.success for s in sols] == stored[f"{name}_success"].tolist()
    assert [s.status for s in sols] == stored[f"{name}_status"].tolist()
    assert [s.solver for s in sols] == stored[f"{name}_solver"].tolist()
    assert [s.stage for s in sols] == stored[f"{name}_stage"].tolist()
    labels = teacher.label(states[:5])
    np.testing.assert_allclose(labels.controls, stored[f"{name}_controls"][:5], atol=1e-9, rtol=0)
