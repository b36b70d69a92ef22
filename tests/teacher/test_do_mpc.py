"""The do-mpc adapter: labels equal do-mpc's own make_step, the teacher travels to workers, bad input."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytest.importorskip("do_mpc")

from ampc.teacher import DoMPCTeacher, TeacherError, check_teacher, from_do_mpc  # noqa: E402
from ampc.teacher import base  # noqa: E402
from tests.do_mpc_models import quiet, small_model, small_mpc  # noqa: E402


def make_step_controls(mpc, states: np.ndarray, nx: int) -> np.ndarray:
    """do-mpc's labels under its fresh-guess rule (that of its AMPCSampler): per state
    ``mpc.x0 = x; mpc.u0 = u_prev; mpc.set_initial_guess(); mpc.make_step(x)``."""
    out = []
    with quiet():
        for s in states:
            mpc.x0 = s[:nx]
            if len(s) > nx:
                mpc.u0 = s[nx:]
            mpc.set_initial_guess()
            out.append(np.asarray(mpc.make_step(s[:nx])).ravel())
    return np.array(out)


@pytest.fixture(scope="module")
def cstr():
    from examples.cstr_do_mpc import make_mpc, make_teacher

    with quiet():
        return make_teacher(), make_mpc()


BOX = [[-1.0, 1.0], [-1.0, 1.0]]


# ---------------------------------------------------------------------- labels equal make_step
def test_cstr_labels_equal_make_step_on_50_states(cstr):
    teacher, mpc = cstr
    assert teacher.input_rate and teacher.plant.state_names[-2:] == ("F_prev", "Q_dot_prev")
    box = teacher.plant.state_box
    states = np.random.default_rng(1).uniform(box[:, 0], box[:, 1], (50, teacher.plant.nx))
    labels = teacher.label(states)
    reference = make_step_controls(mpc, states, teacher.plant.base_nx)
    assert labels.success.all(), labels.status[~labels.success]
    # the same NLP from the same guess: equal to 1e-5 in the inputs' own units (F in 1/h, Q_dot in kW;
    # in practice bit for bit), so no row needs the distinct-local-minimum clause
    np.testing.assert_allclose(labels.controls, reference, rtol=0, atol=1e-5)
    assert np.all(labels.iterations > 0) and np.all(np.isfinite(labels.cost)) and np.all(labels.solve_time_s > 0)
    assert set(labels.solver) == {"do-mpc:ipopt"} and set(labels.status) == {"ok"}
    # the label is a function of the state alone: relabelling in another order gives the same controls
    again = teacher.label(states[::-1])
    np.testing.assert_allclose(again.controls[::-1], labels.controls, rtol=0, atol=1e-9)


@pytest.mark.parametrize("symvar_type", ["SX", "MX"])
def test_no_rterm_labels_equal_make_step_with_fixed_parameter(symvar_type):
    mpc = small_mpc(small_model(p=True, symvar_type=symvar_type))
    teacher = from_do_mpc(mpc, state_box=BOX, name="osc")
    assert not teacher.input_rate and teacher.plant.state_names == ("pos", "vel")
    states = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    labels = teacher.label(states)
    reference = make_step_controls(small_mpc(small_model(p=True, symvar_type=symvar_type)), states, 2)
    assert labels.success.all()
    np.testing.assert_allclose(labels.controls, reference, rtol=0, atol=1e-5)
    assert not np.allclose(labels.controls, 0.0)
    # the parameter's value is in the NLP: another value, other labels
    other = from_do_mpc(small_mpc(small_model(p=True, symvar_type=symvar_type), p_values=(2.0,)), state_box=BOX)
    assert np.abs(other.label(states).controls - labels.controls).max() > 1e-3


def test_params_set_the_model_parameters_in_the_nlp_and_the_plant():
    """``params=`` gives a parameter's value as set_uncertainty_values would: labels and plant
    equal those of the MPC set up with that value; the plant's ``params`` are the model's ``_p``."""
    given = from_do_mpc(small_mpc(small_model(p=True), p_values=(0.5,)), state_box=BOX, params={"damping": 1.7})
    built = from_do_mpc(small_mpc(small_model(p=True), p_values=(1.7,)), state_box=BOX)
    default = from_do_mpc(small_mpc(small_model(p=True), p_values=(0.5,)), state_box=BOX)
    assert given.problem.plant.params == built.problem.plant.params == {"damping": 1.7}
    assert default.problem.plant.params == {"damping": 0.5}
    states = np.random.default_rng(3).uniform(-1, 1, (10, 2))
    labels = given.label(states)
    assert labels.success.all()
    np.testing.assert_allclose(labels.controls, make_step_controls(
        small_mpc(small_model(p=True), p_values=(1.7,)), states, 2), rtol=0, atol=1e-5)
    assert np.abs(labels.controls - default.label(states).controls).max() > 1e-3
    u = labels.controls
    np.testing.assert_array_equal(given.plant.step(states, u), built.plant.step(states, u))
    assert np.abs(given.plant.step(states, u) - default.plant.step(states, u)).max() > 1e-3
    # the plant parameter reaches the dynamics: a mismatched simulator steps as the MPC of that value
    mismatched = default.plant.with_mismatch(damping=1.7)
    np.testing.assert_allclose(mismatched.step(states, u), built.plant.step(states, u), rtol=0, atol=1e-12)
    blob = pickle.loads(pickle.dumps(given.plant))
    np.testing.assert_array_equal(blob.step(states, u), given.plant.step(states, u))


def test_params_must_name_model_parameters():
    with pytest.raises(TeacherError, match=r"^params names dampin, not a parameter \(_p\) .*\(its parameters: damping\)"):
        from_do_mpc(small_mpc(small_model(p=True)), state_box=BOX, params={"dampin": 1.0})
    with pytest.raises(TeacherError, match=r"its parameters: none"):
        from_do_mpc(small_mpc(small_model()), state_box=BOX, params={"damping": 1.0})
    with pytest.raises(TeacherError, match=r"^params\['damping'\] must be a finite number, got nan"):
        from_do_mpc(small_mpc(small_model(p=True)), state_box=BOX, params={"damping": float("nan")})


def test_rterm_makes_the_previous_control_a_state():
    mpc = small_mpc(small_model(), rterm=True)
    teacher = from_do_mpc(mpc, state_box=BOX)
    assert teacher.plant.state_names == ("pos", "vel", "force_prev")
    np.testing.assert_array_equal(teacher.plant.state_box[2], [-1.0, 1.0])
    x = np.array([[0.5, 0.0, -1.0], [0.5, 0.0, 1.0]])
    labels = teacher.label(x)
    assert labels.success.all()
    assert labels.controls[0, 0] < labels.controls[1, 0] - 1e-3  # u_prev pulls the first control
    np.testing.assert_allclose(labels.controls, make_step_controls(small_mpc(small_model(), rterm=True), x, 2),
                               atol=2e-5)
    # the augmented plant carries u_prev forward
    np.testing.assert_allclose(teacher.plant.step(x, labels.controls)[:, 2], labels.controls[:, 0])
    # outside starts leave the box in (pos, vel) only: force_prev stays within the input bounds
    from ampc.data import sample_initial_states

    outside = sample_initial_states(teacher.plant, 200, "outside", np.random.default_rng(0))
    assert np.abs(outside[:, 2]).max() <= 1.0 and np.abs(outside[:, :2]).max(axis=1).min() > 1.0


# ---------------------------------------------------------------------- the simulation plant
def test_plant_integrates_the_model_rhs(cstr):
    teacher, _ = cstr
    plant = teacher.problem.plant
    assert plant.dt == 0.005 and plant.substeps == 4
    assert plant.state_names == ("C_a", "C_b", "T_R", "T_K") and plant.control_names == ("F", "Q_dot")
    np.testing.assert_array_equal(plant.control_bounds, [[5.0, 100.0], [-8500.0, 0.0]])
    x, u = np.array([0.8, 0.5, 134.14, 130.0]), np.array([5.0, 0.0])
    xdot = np.asarray(plant.continuous(x, u)).ravel()
    # dT_K/dt = (Q_dot + K_w A_R (T_R - T_K)) / (m_k Cp_k)
    assert xdot[3] == pytest.approx((0.0 + 4032.0 * 0.215 * (134.14 - 130.0)) / 10.0)


def test_discrete_model_uses_its_map():
    mpc = small_mpc(small_model(discrete=True))
    teacher = from_do_mpc(mpc, state_box=BOX)
    x, u = np.array([[0.5, -0.2]]), np.array([[0.3]])
    expect = [0.5 + 0.1 * -0.2, -0.2 + 0.1 * (-0.5 + 0.5 * 0.2 + 0.3)]
    np.testing.assert_allclose(teacher.plant.step(x, u)[0], expect, atol=1e-12)
    np.testing.assert_allclose(teacher.label(x).controls, make_step_controls(
        small_mpc(small_model(discrete=True)), x, 2), atol=2e-5)


# ---------------------------------------------------------------------- workers
def test_teacher_pickles_as_data_and_rebuilds_without_the_mpc(cstr, monkeypatch):
    teacher, _ = cstr
    check_teacher(teacher, "cstr")
    blob = pickle.dumps(teacher)
    assert b"do_mpc.controller" not in blob and len(blob) < 2_000_000
    monkeypatch.setattr(base, "_TEACHERS", {})  # as in a fresh worker process
    other = pickle.loads(blob)
    assert other is not teacher and isinstance(other, DoMPCTeacher)
    assert other.fingerprint() == teacher.fingerprint()
    states = teacher.plant.state_box.mean(axis=1)[None, :]
    np.testing.assert_array_equal(other.label(states).controls, teacher.label(states).controls)
    assert pickle.loads(pickle.dumps(teacher.plant)).step(states, [[10.0, -100.0]]).shape == (1, 6)


def test_fingerprint_changes_with_the_mpc():
    a = from_do_mpc(small_mpc(small_model()), state_box=BOX)
    b = from_do_mpc(small_mpc(small_model(), rterm=True), state_box=BOX)
    c = from_do_mpc(small_mpc(small_model()), state_box=BOX)
    assert a.fingerprint() != b.fingerprint() and a.fingerprint() == c.fingerprint()
    assert a.describe()["kind"] == "do-mpc"


# ---------------------------------------------------------------------- bad input
def test_mpc_not_set_up():
    mpc = small_mpc(small_model(), setup=False)
    with pytest.raises(TeacherError, match=r"not set up: call mpc.setup\(\)"):
        from_do_mpc(mpc, state_box=BOX)


def test_not_an_mpc():
    with pytest.raises(TeacherError, match="takes a do_mpc.controller.MPC, got a dict"):
        from_do_mpc({}, state_box=BOX)


def test_wrong_state_box_shape():
    mpc = small_mpc(small_model())
    with pytest.raises(TeacherError, match=r"state_box must have shape \(2, 2\).*\(pos, vel\), got \(3, 2\)"):
        from_do_mpc(mpc, state_box=[[-1, 1]] * 3)


def test_time_varying_parameters_are_refused():
    mpc = small_mpc(small_model(tvp=True))
    with pytest.raises(TeacherError, match=r"time-varying parameters \(damping\)"):
        from_do_mpc(mpc, state_box=BOX)


def test_several_uncertain_parameter_values_are_refused():
    mpc = small_mpc(small_model(p=True), p_values=(0.5, 0.6, 0.4))
    with pytest.raises(TeacherError, match=r"uncertain parameters \(damping\) with 3 value combinations"):
        from_do_mpc(mpc, state_box=BOX)


def test_unbounded_inputs_need_control_bounds():
    mpc = small_mpc(small_model(), u_bounds=False)
    with pytest.raises(TeacherError, match="no finite bounds on input.*force.*control_bounds="):
        from_do_mpc(mpc, state_box=BOX)
    teacher = from_do_mpc(mpc, state_box=BOX, control_bounds=[[-2.0, 2.0]])
    np.testing.assert_array_equal(teacher.plant.control_bounds, [[-2.0, 2.0]])



def test_control_bounds_replace_the_plants_not_the_nlps():
    """Given control_bounds bound the plant (clipping, u_prev's box); the labels keep the MPC's [-1, 1]."""
    mpc_default = from_do_mpc(small_mpc(small_model(), rterm=True), state_box=BOX)
    wide = from_do_mpc(small_mpc(small_model(), rterm=True), state_box=BOX, control_bounds=[[-3.0, 3.0]])
    np.testing.assert_array_equal(wide.plant.control_bounds, [[-3.0, 3.0]])
    np.testing.assert_array_equal(wide.plant.state_box[2], [-3.0, 3.0])
    states = np.array([[0.9, 0.9, 0.0], [-0.9, -0.9, 0.0]])
    np.testing.assert_array_equal(wide.label(states).controls, mpc_default.label(states).controls)
    assert np.abs(wide.label(states).controls).max() <= 1.0 + 1e-8
    with pytest.raises(TeacherError, match=r"^control_bounds must be finite, .*\(force\), got \[\[-inf, 1.0\]\]"):
        from_do_mpc(small_mpc(small_model()), state_box=BOX, control_bounds=[[-np.inf, 1.0]])

def test_label_bad_states_and_params():
    teacher = from_do_mpc(small_mpc(small_model()), state_box=BOX)
    with pytest.raises(TeacherError, match=r"labels states of 2 columns \(pos, vel\), got shape \(1, 3\)"):
        teacher.label(np.zeros((1, 3)))
    with pytest.raises(TeacherError, match="takes no parameters"):
        teacher.label(np.zeros((1, 2)), params=np.zeros((1, 1)))


def test_failed_solves_are_kept_and_marked(cstr):
    teacher, mpc = cstr
    # T_R near its hard lower bound of 50 degC and falling: no feasible plan (do-mpc's make_step agrees)
    state = np.array([[1.31, 0.613, 53.688, 51.487, 82.261, -741.578]])
    labels = teacher.label(state)
    assert not labels.success[0] and labels.status[0] == "ipopt:Infeasible_Problem_Detected"
    make_step_controls(mpc, state, 4)
    assert not mpc.solver_stats["success"]


def test_a_worker_process_labels_without_do_mpc(cstr, tmp_path):
    """The pickled teacher is rebuilt in a fresh interpreter that never imports do-mpc."""
    import json
    import os
    import subprocess
    import sys

    teacher, _ = cstr
    state = teacher.plant.state_box.mean(axis=1)[None, :]
    script = ("import json, pickle, sys, numpy as np\n"
              "teacher = pickle.loads(sys.stdin.buffer.read())\n"
              f"u = teacher.label(np.array({state.tolist()})).controls\n"
              "assert 'do_mpc' not in sys.modules\n"
              "print(json.dumps(u.tolist()))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", script], input=pickle.dumps(teacher), capture_output=True,
                         env=env, timeout=120, check=True)
    np.testing.assert_array_equal(json.loads(out.stdout), teacher.label(state).controls)


def test_benchmark_closed_loop_scores_the_mpc_and_a_poor_policy():
    from benchmarks.peer import closed_loop_on_starts

    teacher = from_do_mpc(small_mpc(small_model(), rterm=True), state_box=BOX)
    starts = np.array([[0.8, 0.0, 0.0], [-0.6, 0.3, 0.5]])
    target = {"pos": (0.0, 0.05), "vel": (0.0, 0.05)}
    mpc = closed_loop_on_starts(None, teacher, starts, steps=60, target=target)
    assert mpc["success_rate"] == 1.0 and mpc["rmse_policy_states_over_range"] < 1e-6
    push = closed_loop_on_starts(lambda x: np.full((len(x), 1), 5.0), teacher, starts, steps=60, target=target)
    assert push["success_rate"] == 0.0 and push["rmse_policy_states"][0] > 0.05
    np.testing.assert_array_equal(push["controls"], 1.0)  # clipped to the bound
    np.testing.assert_array_equal(push["states"][:, 1:, 2], 1.0)  # u_prev carries the applied control
