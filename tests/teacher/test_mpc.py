import numpy as np
import pytest

from ampc.data import sample_initial_states
from ampc.errors import AmpcError
from ampc.jobs import label_states
from ampc.parallel import make_executor
from ampc.teacher import MPCConfig, MPCTeacher, lqr


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_double_integrator_mpc_equals_lqr(double_integrator, rng, solver):
    teacher = MPCTeacher(double_integrator, MPCConfig(solver=solver, fallback=None))
    k, _ = lqr(double_integrator, teacher.q, teacher.r)
    states = rng.uniform(-0.05, 0.05, size=(20, 4))  # small: no constraint is active
    labels = teacher.label(states)
    assert labels.success.all()
    assert np.all(np.abs(states @ k.T) < 9)  # the LQR law itself stays inside the bounds
    np.testing.assert_allclose(labels.controls, -states @ k.T, atol=1e-6, rtol=0)


def test_solution_reports_status_iterations_and_time(bicycle):
    teacher = MPCTeacher(bicycle)
    sol = teacher.solve([0.5, -0.5, 0.2, 0.1])
    assert sol.success and sol.status == "ok" and sol.solver == "fatrop"
    assert sol.iterations > 0 and sol.solve_time_s > 0 and np.isfinite(sol.cost)
    assert sol.states.shape == (21, 4) and sol.controls.shape == (20, 2)
    np.testing.assert_allclose(sol.states[0], [0.5, -0.5, 0.2, 0.1], atol=1e-9)
    np.testing.assert_allclose(sol.states[1], bicycle.step(sol.states[:1], sol.controls[:1])[0], atol=1e-7)


def test_failed_solve_is_recorded_not_replaced(bicycle):
    teacher = MPCTeacher(bicycle, MPCConfig(max_iter=1, fallback=None))
    labels = teacher.label(np.array([[1.9, 1.9, 0.9, 0.9]]))
    assert not labels.success[0]
    assert labels.status[0].startswith("fatrop:") and labels.iterations[0] >= 1


def _fast_and_reference(plant, states):
    executor = make_executor(2)
    try:
        fast = label_states(plant, MPCConfig(), states, executor=executor, chunk_size=25)
        ref = label_states(plant, MPCConfig(solver="ipopt", fallback=None), states, executor=executor, chunk_size=25)
    finally:
        executor.close()
    return fast, ref


def test_fast_solver_agrees_with_ipopt_on_200_inside_states(bicycle):
    states = sample_initial_states(bicycle, 200, "inside", np.random.default_rng(7))
    fast, ref = _fast_and_reference(bicycle, states)
    assert ref.success.all() and fast.success.all()
    diff = np.abs(fast.controls - ref.controls).max(axis=1)
    assert diff.max() <= 1e-6, f"{(diff > 1e-6).sum()} states differ, worst {diff.max():.3g}"


def test_fast_solver_outside_the_box_differs_only_at_distinct_local_minima(bicycle):
    """Outside the box the OCP has several local minima (SPEC section 2).

    From the same deterministic guess fatrop and IPOPT agree to 1e-6 on almost every state; where
    they do not, each answer is a genuine local optimum: IPOPT restarted from fatrop's trajectory
    stays at fatrop's control, and fatrop restarted from IPOPT's stays at IPOPT's.
    """
    states = sample_initial_states(bicycle, 200, "outside", np.random.default_rng(8))
    fast, ref = _fast_and_reference(bicycle, states)
    assert fast.success.sum() >= ref.success.sum()  # no more failures than IPOPT
    diff = np.abs(fast.controls - ref.controls).max(axis=1)
    differ = np.flatnonzero(diff > 1e-6)
    assert len(differ) <= 4, f"{len(differ)} of 200 outside states differ"
    fast_teacher = MPCTeacher(bicycle)
    ref_teacher = MPCTeacher(bicycle, MPCConfig(solver="ipopt", fallback=None))
    for i in differ:
        f_sol, r_sol = fast_teacher.solve(states[i]), ref_teacher.solve(states[i])
        again_ipopt = ref_teacher.resolve_from(states[i], f_sol)
        again_fatrop = fast_teacher.resolve_from(states[i], r_sol)
        np.testing.assert_allclose(again_ipopt.control, f_sol.control, atol=1e-5)
        np.testing.assert_allclose(again_fatrop.control, r_sol.control, atol=1e-5)


def test_labels_are_a_function_of_the_state_alone(bicycle):
    rng = np.random.default_rng(3)
    states = sample_initial_states(bicycle, 24, "outside", rng)
    serial = MPCTeacher(bicycle).label(states)
    order = rng.permutation(len(states))
    executor = make_executor(2)
    try:
        shuffled = label_states(bicycle, MPCConfig(), states[order], executor=executor, chunk_size=5)
        twice = label_states(bicycle, MPCConfig(), np.concatenate([states, states]), executor=executor, chunk_size=7)
    finally:
        executor.close()
    np.testing.assert_array_equal(shuffled.controls, serial.controls[order])
    np.testing.assert_array_equal(twice.controls[:24], serial.controls)
    np.testing.assert_array_equal(twice.controls[24:], serial.controls)


def test_several_guesses_keep_the_cheapest(bicycle):
    states = sample_initial_states(bicycle, 30, "inside", np.random.default_rng(1))
    one = MPCTeacher(bicycle, MPCConfig(guesses=("lqr",))).label(states)
    both = MPCTeacher(bicycle, MPCConfig(guesses=("lqr", "zero"))).label(states)
    zero = MPCTeacher(bicycle, MPCConfig(guesses=("zero",))).label(states)
    assert np.all(both.cost <= np.minimum(one.cost, zero.cost) + 1e-9)


@pytest.mark.parametrize("kwargs, message", [
    ({"solver": "cplex"}, "unknown solver"), ({"horizon": 0}, "horizon"), ({"guesses": ("warm",)}, "initial guess"),
])
def test_bad_mpc_settings(kwargs, message):
    with pytest.raises(AmpcError, match=message):
        MPCConfig(**kwargs)
