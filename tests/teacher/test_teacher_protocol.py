"""The Teacher protocol: labels of a callable, one build per process, pickling as a recipe, import paths."""

import pickle

import numpy as np
import pytest

from ampc.ocp import OCP, OCPError
from ampc.plants import make_double_integrator
from ampc.teacher import CallableTeacher, Labels, MPCConfig, MPCTeacher, TeacherError, cached_teacher, load_teacher


def lqr_law(states):
    plant = make_double_integrator()
    return np.clip(-np.asarray(states) @ OCP(plant).lqr_gain.T, plant.u_low, plant.u_high)


def test_a_callable_teacher_labels_with_a_record():
    plant = make_double_integrator()
    teacher = CallableTeacher(plant, lqr_law, name="lqr")
    labels = teacher.label(np.array([[0.5, 0.0, 0.0, 0.0], [100.0, 0.0, 0.0, 0.0]]))
    assert isinstance(labels, Labels) and labels.controls.shape == (2, 2) and labels.success.all()
    assert labels.controls[1, 0] == plant.u_low[0]  # saturated at the bound
    assert list(labels.solver) == ["lqr", "lqr"] and list(labels.status) == ["ok", "ok"]
    assert teacher.fingerprint() == CallableTeacher(plant, lqr_law, name="lqr").fingerprint()
    assert teacher.fingerprint() != CallableTeacher(plant, lqr_law, version="2").fingerprint()
    nan = CallableTeacher(plant, lambda x: np.full((len(x), 2), np.nan)).label(np.zeros((1, 4)))
    assert not nan.success[0] and nan.status[0].endswith("non_finite")


def test_a_callable_teacher_of_the_wrong_shape_or_that_raises_is_one_error():
    plant = make_double_integrator()
    with pytest.raises(TeacherError, match="must return controls of shape"):
        CallableTeacher(plant, lambda x: np.zeros((len(x), 3))).label(np.zeros((2, 4)))

    def broken(x):
        raise KeyError("mass")

    with pytest.raises(TeacherError, match="raised KeyError"):
        CallableTeacher(plant, broken).label(np.zeros((1, 4)))


def test_an_mpc_teacher_pickles_as_its_recipe_and_is_built_once_per_process(double_integrator):
    import subprocess
    import sys

    teacher = MPCTeacher.shared(OCP(double_integrator, horizon=6), MPCConfig(jit=False))
    blob = pickle.dumps(teacher)
    assert len(blob) < 200_000  # the OCP and settings, not compiled solvers
    assert pickle.loads(blob) is teacher and cached_teacher(teacher) is teacher  # this process has it
    # a fresh process builds it from the recipe once, then reuses it
    code = ("import pickle, sys, numpy as np; blob = sys.stdin.buffer.read(); a = pickle.loads(blob); "
            "b = pickle.loads(blob); print(a is b); print(a.fingerprint()); "
            "print(repr(a.label(np.array([[0.3, -0.2, 0.1, 0.0]])).controls.tolist()))")
    out = subprocess.run([sys.executable, "-c", code], input=blob, capture_output=True, check=True, timeout=300)
    same, fingerprint, controls = out.stdout.decode().strip().splitlines()[-3:]
    assert same == "True" and fingerprint == teacher.fingerprint()
    np.testing.assert_array_equal(eval(controls), teacher.label(np.array([[0.3, -0.2, 0.1, 0.0]])).controls)


def test_the_fingerprint_follows_what_is_optimised(double_integrator):
    # an interpreted teacher (no compile: the fingerprint is what is compared, and jit is not in it)
    base = MPCTeacher.shared(OCP(double_integrator, horizon=6), MPCConfig(jit=False)).fingerprint()
    assert base == MPCTeacher._key(OCP(double_integrator, horizon=6), MPCConfig())
    assert base != MPCTeacher._key(OCP(double_integrator, horizon=6, Q=[1.0, 2.0, 1.0, 1.0]), MPCConfig())
    assert base != MPCTeacher._key(OCP(double_integrator, horizon=6), MPCConfig(solver="ipopt"))
    # compiled or interpreted, the same label map
    assert base == MPCTeacher._key(OCP(double_integrator, horizon=6), MPCConfig(jit=True))


def test_ocp_errors_are_one_line(double_integrator):
    with pytest.raises(OCPError, match="Q must be 4 x 4"):
        OCP(double_integrator, Q=[1.0, 2.0, 3.0])
    with pytest.raises(OCPError, match="not a CasADi expression"):
        OCP(double_integrator, stage_cost=lambda x, u, p: "cost")
    with pytest.raises(OCPError, match="must return a scalar"):
        OCP(double_integrator, stage_cost=lambda x, u, p: x)
    with pytest.raises(OCPError, match="raised"):
        OCP(double_integrator, stage_cost=lambda x, u, p: x[5])
    with pytest.raises(OCPError, match="empty or inverted"):
        from ampc.ocp import Parameter

        Parameter("mass", 2.0, 1.0)


def test_load_teacher_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "userteacher.py").write_text("def make():\n    return 3\n")
    with pytest.raises(TeacherError, match="not a Teacher"):
        load_teacher("userteacher:make")
    with pytest.raises(TeacherError, match="import path"):
        load_teacher("userteacher")


def test_no_label_can_hang_an_ipopt_solve_has_a_wall_clock_limit(double_integrator):
    """issue 14: a label must not hang; one past the limit is a failed label, kept and marked."""
    x = np.array([[1.0, 0.5, -1.0, 0.0]])
    late = MPCTeacher(double_integrator, MPCConfig(solver="ipopt", fallback=None, time_limit=1e-6, jit=False))
    labels = late.label(x)
    assert not labels.success[0] and labels.status[0] == "ipopt:Maximum_WallTime_Exceeded"
    assert MPCTeacher(double_integrator, MPCConfig(solver="ipopt", fallback=None, jit=False)).label(x).success[0]
    with pytest.raises(Exception, match="time_limit must be positive"):
        MPCConfig(time_limit=0)


def test_teachers_of_plants_that_differ_only_in_their_bounds_are_not_shared(double_integrator):
    """The OCP's fingerprint covers the plant's boxes: a plant with other control bounds (the same
    dynamics) must not get the cached teacher of the first (it did, in one full test run)."""
    import dataclasses

    narrow = dataclasses.replace(double_integrator, control_bounds=[[-2.0, 2.0], [-2.0, 2.0]])
    wide_teacher = MPCTeacher.shared(OCP(double_integrator, horizon=6), MPCConfig(jit=False))  # interpreted: no compile
    narrow_teacher = MPCTeacher.shared(OCP(narrow, horizon=6), MPCConfig(jit=False))
    assert narrow_teacher is not wide_teacher and narrow_teacher.plant.u_high[0] == 2.0
    assert OCP(narrow).fingerprint != OCP(double_integrator).fingerprint
