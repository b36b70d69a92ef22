"""A teacher whose compiled libraries are not cached yet labels on CasADi's virtual machine while
they compile, then switches to them with the same labels; the compilers' memory is bounded."""

import multiprocessing as mp
import threading
import time

import numpy as np
import pytest

from ampc.data import sample_initial_states
from ampc.ocp import OCP
from ampc.teacher import MPCConfig, MPCTeacher
from ampc.teacher import jit as teacher_jit

needs_cc = pytest.mark.skipif(teacher_jit.find_compiler() is None, reason="no C compiler")


def _label_until_compiled(teacher, states, timeout=120.0):
    """Solves until ``teacher`` switched to its compiled libraries (a solve switches once they exist)."""
    deadline = time.monotonic() + timeout
    while not teacher.compiled and time.monotonic() < deadline:
        teacher.solve(states[0])
        time.sleep(0.05)
    return teacher.compiled, teacher.label(states)


def _in_forked_worker(teacher, states, queue):
    compiled = teacher.wait_compiled(120)  # polls the cache: the compile runs in the parent
    labels = teacher.label(states)
    queue.put((compiled, labels.controls, labels.iterations))


@needs_cc
def test_a_cold_teacher_labels_before_its_compile_ends_and_the_same_after(bicycle, tmp_path, monkeypatch):
    monkeypatch.setenv("AMPC_CACHE_DIR", str(tmp_path))
    release, run = threading.Event(), teacher_jit.subprocess.run

    def held_compiler(*args, **kwargs):  # the compilers start only when the test says so
        assert release.wait(120)
        return run(*args, **kwargs)

    monkeypatch.setattr(teacher_jit.subprocess, "run", held_compiler)
    teacher = MPCTeacher(OCP(bicycle, horizon=6), MPCConfig())
    states = sample_initial_states(bicycle, 12, "inside", np.random.default_rng(3))
    before = teacher.label(states)
    assert not teacher.compiled and before.success.all()
    # a worker forked while the compile runs: its copy has no compile thread, and switches once
    # the parent's thread has put the libraries into the cache (wait_compiled: once they are there)
    queue = mp.get_context("fork").Queue()
    worker = mp.get_context("fork").Process(target=_in_forked_worker, args=(teacher, states, queue))
    worker.start()
    release.set()
    compiled, after = _label_until_compiled(teacher, states)
    assert compiled and len(teacher.libraries) == 5
    for field in ("controls", "iterations", "status", "solver", "cost"):
        np.testing.assert_array_equal(getattr(after, field), getattr(before, field))
    in_worker, controls, iterations = queue.get(timeout=120)
    worker.join(30)
    assert in_worker
    np.testing.assert_array_equal(controls, before.controls)
    np.testing.assert_array_equal(iterations, before.iterations)
    # a later teacher of the same problem loads the cached libraries at once
    assert MPCTeacher(OCP(bicycle, horizon=6), MPCConfig()).compiled


@needs_cc
def test_jit_true_waits_for_the_compile(bicycle, tmp_path, monkeypatch):
    monkeypatch.setenv("AMPC_CACHE_DIR", str(tmp_path))
    teacher = MPCTeacher(OCP(bicycle, horizon=4), MPCConfig(guesses=("zero",), jit=True))
    assert teacher.compiled and teacher.wait_compiled(0)
    assert all(lib.is_file() for lib in teacher.libraries)


def test_compilers_run_within_the_memory_bound(monkeypatch):
    running, peak, lock = [0], [0], threading.Lock()

    def fake_compile(tag, key, sources):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.2)
        with lock:
            running[0] -= 1
        return teacher_jit.Path(f"/nonexistent/{key[0]}.so")

    monkeypatch.setattr(teacher_jit, "compile_cached", fake_compile)
    monkeypatch.setattr(teacher_jit, "find_compiler", lambda: "/bin/true")
    source = ["x" * 1_000_000]
    one = teacher_jit.compiler_memory(source)
    jobs = [("t", [f"k{i}"], source) for i in range(5)]
    bounded = teacher_jit.Compiles(jobs, workers=8, memory=int(2.5 * one))
    assert [p.name for p in bounded.result(60)] == [f"k{i}.so" for i in range(5)]
    assert peak[0] == 2 and bounded.peak == (2, 2 * one)
    peak[0] = 0
    by_cores = teacher_jit.Compiles(jobs, workers=3, memory=None)
    by_cores.result(60)
    assert peak[0] == 3 and by_cores.peak[0] == 3
    peak[0] = 0
    alone = teacher_jit.Compiles(jobs[:2], workers=8, memory=one // 2)  # larger than the bound: one at a time
    alone.result(60)
    assert peak[0] == 1


def test_compiler_memory_grows_with_the_source():
    small, large = teacher_jit.compiler_memory(["x" * 1000]), teacher_jit.compiler_memory(["x" * 10**7])
    assert large - small == teacher_jit.COMPILER_BYTES_PER_SOURCE_BYTE * (10**7 - 1000)
    available = teacher_jit.available_memory()
    assert available is None or available > 0


@needs_cc
def test_a_process_that_ends_while_its_compile_runs_says_so_and_leaves_the_cache_filled(tmp_path):
    """A short job (a few labels on the VM) ends before the compile: the process says why it waits,
    waits, and the next teacher of the problem loads the libraries without compiling."""
    import os
    import subprocess
    import sys

    from ampc.teacher.jit import EXIT_NOTICE

    code = ("import numpy as np\n"
            "from ampc.ocp import OCP\nfrom ampc.plants import make_bicycle\nfrom ampc.teacher import MPCConfig, MPCTeacher\n"
            "t = MPCTeacher(OCP(make_bicycle(), horizon=4), MPCConfig())\n"
            "assert t.compiling is not None and not t.compiled\n"
            "assert t.label(np.zeros((1, 4))).success.all()\n")
    env = {**os.environ, "AMPC_CACHE_DIR": str(tmp_path)}
    first = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    assert EXIT_NOTICE in first.stderr
    again = ("from ampc.ocp import OCP\nfrom ampc.plants import make_bicycle\nfrom ampc.teacher import MPCConfig, MPCTeacher\n"
             "t = MPCTeacher(OCP(make_bicycle(), horizon=4), MPCConfig())\n"
             "print(t.compiled, t.compiling is None)\n")
    second = subprocess.run([sys.executable, "-c", again], env=env, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stderr
    assert second.stdout.split() == ["True", "True"] and EXIT_NOTICE not in second.stderr


@needs_cc
def test_a_compile_that_would_not_fit_in_memory_is_not_started(bicycle, tmp_path, monkeypatch):
    """The largest library's compiler, by its estimate, needs more than the memory there is: the
    teacher says so with the estimate and labels on CasADi's VM (same labels), no compiler runs."""
    monkeypatch.setenv("AMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(teacher_jit, "available_memory", lambda: 100 * 2**20)  # 100 MiB
    started = []
    monkeypatch.setattr(teacher_jit.subprocess, "run", lambda *a, **k: started.append(a))
    for jit in (None, True):
        with pytest.warns(UserWarning, match=r"would need about .* GB \(estimated from its .* MB of C\) and 0.1 GB"):
            teacher = MPCTeacher(OCP(bicycle, horizon=6), MPCConfig(jit=jit))
        assert not teacher.compiled and teacher.compiling is None and not started
        assert teacher.label(np.zeros((1, bicycle.nx))).success.all()
