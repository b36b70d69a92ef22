import multiprocessing as mp

import numpy as np
import pytest

from ampc.data import sample_initial_states
from ampc.errors import AmpcError
from ampc.jobs import label_states
from ampc.ocp import OCP
from ampc.parallel import make_executor
from ampc.teacher import MPCConfig, MPCTeacher, lqr
from ampc.teacher import jit as teacher_jit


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
    # interpreted: max_iter is in the compiled library's key, and one solve needs no compile
    teacher = MPCTeacher(bicycle, MPCConfig(max_iter=1, fallback=None, jit=False))
    labels = teacher.label(np.array([[1.9, 1.9, 0.9, 0.9]]))
    assert not labels.success[0]
    assert labels.status[0].startswith("fatrop:") and labels.iterations[0] >= 1


def _fast_and_reference(plant, states):
    executor = make_executor(2)
    try:
        fast = label_states(MPCTeacher.shared(plant, MPCConfig()), states, executor=executor, chunk_size=25)
        ref = label_states(MPCTeacher.shared(plant, MPCConfig(solver="ipopt", fallback=None)), states, executor=executor, chunk_size=25)
    finally:
        executor.close()
    return fast, ref


def _assert_distinct_local_minima(plant, states, differ):
    """Where fatrop and IPOPT differ, each answer is a genuine local optimum of the full OCP:
    IPOPT restarted from fatrop's trajectory stays at fatrop's control, and fatrop restarted
    from IPOPT's stays at IPOPT's."""
    fast_teacher = MPCTeacher(plant)
    ref_teacher = MPCTeacher(plant, MPCConfig(solver="ipopt", fallback=None))
    for i in differ:
        f_sol, r_sol = fast_teacher.solve(states[i]), ref_teacher.solve(states[i])
        again_ipopt = ref_teacher.resolve_from(states[i], f_sol)
        again_fatrop = fast_teacher.resolve_from(states[i], r_sol)
        np.testing.assert_allclose(again_ipopt.control, f_sol.control, atol=1e-5)
        np.testing.assert_allclose(again_fatrop.control, r_sol.control, atol=1e-5)


def test_fast_solver_agrees_with_ipopt_on_200_inside_states(bicycle):
    """Inside the box the default teacher's first control equals IPOPT's to 1e-6 on all but at
    most 1% of the states, where the two reach distinct local minima of the non-convex OCP.

    (benchmarks/teacher.py measures the rate on more states: ~0.3% of random inside states, about
    as often as IPOPT itself lands elsewhere when only its mu_init changes from 0.1 to 0.05 --
    on these 200 states, twice.)"""
    states = sample_initial_states(bicycle, 200, "inside", np.random.default_rng(7))
    fast, ref = _fast_and_reference(bicycle, states)
    assert ref.success.all() and fast.success.all()
    diff = np.abs(fast.controls - ref.controls).max(axis=1)
    differ = np.flatnonzero(diff > 1e-6)
    assert len(differ) <= 2, f"{len(differ)} states differ, worst {diff.max():.3g}"
    assert np.median(diff) < 1e-8
    _assert_distinct_local_minima(bicycle, states, differ)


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
    _assert_distinct_local_minima(bicycle, states, differ)


def test_presolved_labels_are_local_minima_of_the_full_ocp(bicycle):
    """Step 1 (the OCP without any bounds, then without state bounds) gives a label only when its
    trajectory stays in the box (and, without any bounds, its controls strictly inside theirs);
    that trajectory is then a local minimum of the full OCP: IPOPT on the full OCP, started there,
    stays there, at the same cost."""
    teacher = MPCTeacher(bicycle)
    ref_teacher = MPCTeacher(bicycle, MPCConfig(solver="ipopt", fallback=None))
    states = sample_initial_states(bicycle, 60, "inside", np.random.default_rng(4))
    sols = [teacher.solve(x) for x in states]
    stages = {s.stage for s in sols}
    assert {"unbounded", "presolve", "full"} <= stages  # every path is exercised
    low, high = bicycle.state_low, bicycle.state_high
    for x, sol in zip(states, sols):
        if sol.stage not in ("unbounded", "presolve"):
            continue
        assert np.all(sol.states[1:] >= low) and np.all(sol.states[1:] <= high)
        if sol.stage == "unbounded":
            assert np.all(np.abs(sol.controls) < bicycle.u_high)
        again = ref_teacher.resolve_from(x, sol)
        assert again.success
        np.testing.assert_allclose(again.control, sol.control, atol=1e-6)
        np.testing.assert_allclose(again.cost, sol.cost, rtol=1e-6, atol=1e-4)


def test_polished_labels_equal_ipopt(bicycle):
    """Where fatrop stalls near a solution of the full OCP (step 4), IPOPT warm-started from its
    point reaches IPOPT's own answer from the guess.  (Without the refine step, which otherwise
    finishes most of these states before fatrop stalls.)"""
    teacher = MPCTeacher(bicycle, MPCConfig(refine=False))
    ref_teacher = MPCTeacher(bicycle, MPCConfig(solver="ipopt", fallback=None))
    states = sample_initial_states(bicycle, 30, "outside", np.random.default_rng(8))
    sols = [teacher.solve(x) for x in states]
    polished = [i for i, s in enumerate(sols) if s.stage == "polish"]
    assert len(polished) >= 3
    for i in polished:
        assert sols[i].success and sols[i].solver == "ipopt"
        np.testing.assert_allclose(sols[i].control, ref_teacher.solve(states[i]).control, atol=1e-6)


def test_refined_labels_are_local_minima_of_the_full_ocp(bicycle):
    """Step 3 (the refine OCP from fatrop's point at refine_tol) gives a local minimum of the full
    OCP: IPOPT on the full OCP, started there with a small barrier parameter, stays there at the
    same cost; and its label is the one fatrop reaches on the full OCP to fatrop_tol (without
    refine) where that converges.  (IPOPT restarted with its default mu_init = 0.1 leaves some of
    these minima for other ones, on state 17 here a cheaper one: those are the labels IPOPT itself
    gives from the guess too.)"""
    teacher = MPCTeacher(bicycle)
    unrefined = MPCTeacher(bicycle, MPCConfig(refine=False))
    ref_teacher = MPCTeacher(bicycle, MPCConfig(solver="ipopt", fallback=None))
    states = np.concatenate([sample_initial_states(bicycle, 20, region, np.random.default_rng(6))
                             for region in ("inside", "outside")])
    sols = [teacher.solve(x) for x in states]
    refined = [i for i, s in enumerate(sols) if s.stage == "refine"]
    assert len(refined) >= 15
    compared = 0
    for i in refined:
        sol = sols[i]
        assert sol.success and sol.solver == "fatrop" and sol.iterations > 0
        np.testing.assert_allclose(sol.states[1], bicycle.step(sol.states[:1], sol.controls[:1])[0], atol=1e-7)
        again = ref_teacher.resolve_from(states[i], sol, mu_init=1e-6)
        assert again.success
        np.testing.assert_allclose(again.control, sol.control, atol=1e-6)
        np.testing.assert_allclose(again.cost, sol.cost, rtol=1e-6, atol=1e-3)
        old = unrefined.solve(states[i])
        if old.stage == "full":
            np.testing.assert_allclose(sol.control, old.control, atol=1e-6)
            compared += 1
    assert compared >= 5


def test_refine_settings_change_the_path_not_the_label(bicycle):
    """Without the refine step (or with fatrop's path cut short by refine_max_iter) the labels are
    those of the full OCP solved to fatrop_tol: the same to 1e-6 on these states."""
    states = sample_initial_states(bicycle, 30, "inside", np.random.default_rng(9))
    default = MPCTeacher(bicycle).label(states)
    short = MPCTeacher(bicycle, MPCConfig(refine_max_iter=3)).label(states)
    unrefined = MPCTeacher(bicycle, MPCConfig(refine=False)).label(states)
    for labels in (short, unrefined):
        assert labels.success.all()
        np.testing.assert_allclose(labels.controls, default.controls, atol=1e-6)


def test_labels_are_a_function_of_the_state_alone(bicycle):
    rng = np.random.default_rng(3)
    states = sample_initial_states(bicycle, 24, "outside", rng)
    serial = MPCTeacher(bicycle).label(states)
    order = rng.permutation(len(states))
    executor = make_executor(2)
    try:
        shuffled = label_states(MPCTeacher.shared(bicycle, MPCConfig()), states[order], executor=executor, chunk_size=5)
        twice = label_states(MPCTeacher.shared(bicycle, MPCConfig()), np.concatenate([states, states]), executor=executor, chunk_size=7)
    finally:
        executor.close()
    np.testing.assert_array_equal(shuffled.controls, serial.controls[order])
    np.testing.assert_array_equal(twice.controls[:24], serial.controls)
    np.testing.assert_array_equal(twice.controls[24:], serial.controls)


@pytest.mark.skipif(teacher_jit.find_compiler() is None, reason="no C compiler")
def test_compiled_and_interpreted_teachers_give_identical_labels(bicycle):
    states = sample_initial_states(bicycle, 30, "inside", np.random.default_rng(5))
    compiled = MPCTeacher(bicycle)
    interpreted = MPCTeacher(bicycle, MPCConfig(jit=False))
    assert compiled.wait_compiled() and not interpreted.compiled
    a, b = compiled.label(states), interpreted.label(states)
    np.testing.assert_array_equal(a.controls, b.controls)
    np.testing.assert_array_equal(a.iterations, b.iterations)


_SOURCE = "double ampc_test_twice(double x) { return 2 * x; }\n"


def _compile_in_child(queue):
    queue.put(str(teacher_jit.compile_functions("test", [_SOURCE])))


@pytest.mark.skipif(teacher_jit.find_compiler() is None, reason="no C compiler")
def test_compiled_ipopt_fallback_and_polish_give_identical_labels(bicycle):
    """IPOPT's fallback and polish evaluate the full OCP's functions from a compiled library too:
    the same numbers as CasADi's virtual machine, bit for bit (on states that need both)."""
    states = sample_initial_states(bicycle, 20, "outside", np.random.default_rng(41))
    compiled, interpreted = MPCTeacher(bicycle), MPCTeacher(bicycle, MPCConfig(jit=False))
    assert compiled.wait_compiled()
    assert compiled._ipopt_library in map(str, compiled.libraries) and interpreted._ipopt_library is None
    a, b = [compiled.solve(x) for x in states], [interpreted.solve(x) for x in states]
    assert {"fallback", "polish"} <= {s.stage for s in a}
    for sa, sb in zip(a, b):
        assert sa.stage == sb.stage and sa.iterations == sb.iterations and sa.solver == sb.solver
        np.testing.assert_array_equal(sa.control, sb.control)
        np.testing.assert_array_equal(sa.states, sb.states)


@pytest.mark.skipif(teacher_jit.find_compiler() is None, reason="no C compiler")
def test_compile_cache_is_shared_atomic_and_keyed_by_source(tmp_path, monkeypatch):
    monkeypatch.setenv("AMPC_CACHE_DIR", str(tmp_path))
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    children = [ctx.Process(target=_compile_in_child, args=(queue,)) for _ in range(3)]
    for child in children:
        child.start()
    paths = {queue.get(timeout=60) for _ in children}
    for child in children:
        child.join()
    assert len(paths) == 1  # concurrent processes compile once and share the library
    lib = next(iter(paths))
    assert lib.startswith(str(tmp_path / "teacher")) and lib.endswith(".so")
    assert sorted(p.suffix for p in (tmp_path / "teacher").iterdir()) == [".lock", ".so"]  # no temp files

    def no_compiler(*args, **kwargs):
        raise AssertionError("a cached library must not be compiled again")

    monkeypatch.setattr(teacher_jit.subprocess, "run", no_compiler)
    assert str(teacher_jit.compile_functions("test", [_SOURCE])) == lib
    monkeypatch.undo()
    monkeypatch.setenv("AMPC_CACHE_DIR", str(tmp_path))
    other = teacher_jit.compile_functions("test", [_SOURCE.replace("2 * x", "3 * x")])
    assert other is not None and str(other) != lib


@pytest.mark.skipif(teacher_jit.find_compiler() is None, reason="no C compiler")
def test_compile_cached_generates_the_sources_only_on_a_miss(tmp_path, monkeypatch):
    monkeypatch.setenv("AMPC_CACHE_DIR", str(tmp_path))
    calls = []

    def sources():
        calls.append(1)
        return [_SOURCE]

    first = teacher_jit.compile_cached("test", ["key-a"], sources)
    again = teacher_jit.compile_cached("test", ["key-a"], sources)
    other = teacher_jit.compile_cached("test", ["key-b"], sources)
    assert first is not None and first == again and other is not None and other != first
    assert len(calls) == 2  # the hit did not generate them


@pytest.mark.skipif(teacher_jit.find_compiler() is None, reason="no C compiler")
def test_a_cached_teacher_loads_without_generating_code(bicycle, monkeypatch):
    config = MPCConfig()  # the default problem: compiled once per session, by whichever test builds it first
    built = MPCTeacher(bicycle, config)  # compiles, or loads what an earlier run compiled
    built.wait_compiled()

    def no_codegen(*args, **kwargs):
        raise AssertionError("a cached problem must not be generated again")

    monkeypatch.setattr(teacher_jit, "nlp_source", no_codegen)
    monkeypatch.setattr(teacher_jit, "function_source", no_codegen)
    loaded = MPCTeacher(bicycle, config)
    assert built.compiled and loaded.compiled and loaded.libraries == built.libraries
    x = [0.5, -0.5, 0.2, 0.1]
    np.testing.assert_array_equal(loaded.solve(x).control, built.solve(x).control)


def test_runtime_limits_share_the_compiled_libraries(bicycle, monkeypatch):
    """Iteration and time limits act when the solver runs, not in its generated C: a teacher that
    differs from the default only in them loads the default problem's libraries, and obeys them."""
    built = MPCTeacher(bicycle, MPCConfig())  # the default problem, compiled once per session
    built.wait_compiled()

    def no_codegen(*args, **kwargs):
        raise AssertionError("a teacher differing only in runtime limits must not generate code")

    monkeypatch.setattr(teacher_jit, "nlp_source", no_codegen)
    monkeypatch.setattr(teacher_jit, "function_source", no_codegen)
    limited = MPCTeacher(bicycle, MPCConfig(max_iter=1, time_limit=30))
    assert limited.compiled and limited.libraries == built.libraries
    x = [2.0, -1.5, 0.6, 0.4]  # far from the origin: one iteration per stage cannot converge
    assert built.solve(x).success and not limited.solve(x).success


def test_no_compiler_falls_back_to_the_virtual_machine(bicycle, monkeypatch):
    monkeypatch.setattr(teacher_jit, "find_compiler", lambda: None)
    teacher = MPCTeacher(OCP(bicycle, horizon=5), MPCConfig())
    assert not teacher.compiled
    assert teacher.solve([0.5, -0.5, 0.2, 0.1]).success


def test_several_guesses_keep_the_cheapest(bicycle):
    states = sample_initial_states(bicycle, 30, "inside", np.random.default_rng(1))
    one = MPCTeacher(bicycle, MPCConfig(guesses=("lqr",))).label(states)
    both = MPCTeacher(bicycle, MPCConfig(guesses=("lqr", "zero"))).label(states)
    zero = MPCTeacher(bicycle, MPCConfig(guesses=("zero",))).label(states)
    assert np.all(both.cost <= np.minimum(one.cost, zero.cost) + 1e-9)


@pytest.mark.parametrize("kwargs, message", [
    ({"solver": "cplex"}, "unknown solver"), ({"guesses": ("warm",)}, "initial guess"),
    ({"fatrop_tol": 0.0}, "tolerance"), ({"fatrop_max_iter": 0}, "iteration"),
    ({"refine_tol": -1e-4}, "refine_tol"), ({"refine_max_iter": 0}, "iteration"),
])
def test_bad_mpc_settings(kwargs, message):
    with pytest.raises(AmpcError, match=message):
        MPCConfig(**kwargs)


@pytest.mark.parametrize("kwargs, message", [
    ({"horizon": 0}, "horizon must be a whole number >= 1"), ({"horizon": 2.5}, "whole number"),
    ({"state_bounds": "loose"}, "state_bounds"), ({"slack_linear": -1.0}, "non-negative"),
])
def test_bad_ocp_settings_are_refused_before_any_plant_is_built(kwargs, message):
    from ampc.ocp.config import OCPConfig

    with pytest.raises(AmpcError, match=message):
        OCPConfig(**kwargs)


def test_bicycle_mpc_closed_loop_meets_the_success_criterion(bicycle, capsys):
    """SPEC section 5's criterion: from 100 inside states at least 99 succeed; controls in bounds."""
    from ampc.evaluate import episode_success
    from ampc.evaluate.reference import mpc_reference

    rng = np.random.default_rng(2024)
    results = {}
    executor = make_executor(2)
    try:
        for region in ("inside", "outside"):
            states = sample_initial_states(bicycle, 100, region, rng)
            run = mpc_reference(MPCTeacher.shared(bicycle, MPCConfig()), states, 250, executor, cache=False)
            assert np.all(np.abs(run.controls) <= 10.0)  # never beyond the hard bounds
            assert np.all(np.abs(run.labels.controls) <= 10.0)
            results[region] = episode_success(bicycle, run.states)
    finally:
        executor.close()
    assert results["inside"].sum() >= 99, f"{results['inside'].sum()} of 100 inside episodes succeeded"
    with capsys.disabled():
        print(f"\nMPC success from 100 outside states: {results['outside'].mean():.2f}")
    assert results["outside"].mean() >= 0.9  # the MPC still converges from outside (rate printed)
