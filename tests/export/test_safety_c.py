"""The safety check in C (ampc.export.safety_c) decides as the Python check does."""

import ctypes
import dataclasses
import shutil
import subprocess

import numpy as np
import pytest

from ampc.errors import AmpcError
from ampc.export.safety_c import SAFETY_C_FILES, export_safety_c, flat_policy
from ampc.policy import Policy, PolicySpec
from ampc.safety.sequence import SafeSequencePolicy, teacher_terminal_set
from ampc.teacher import MPCConfig, MPCTeacher

GCC = shutil.which("gcc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not found: the test compiles the generated C")
HORIZON = 20


def sequence_policy(plant, seed=0):
    base = Policy.from_plant(plant, hidden=(16, 16), seed=seed)
    spec = PolicySpec(**{**{f.name: getattr(base.spec, f.name) for f in dataclasses.fields(PolicySpec)},
                         "sequence_horizon": HORIZON})
    import torch

    torch.manual_seed(seed)
    return Policy(spec).eval()


@pytest.fixture(scope="module", params=[0, 20], ids=["omega", "X_20"])
def setup(request, bicycle, tmp_path_factory):
    """The export with the terminal check x_N in Omega, and with X_20 (Omega reached within 20
    steps of the clipped LQR law)."""
    teacher = MPCTeacher.shared(bicycle, MPCConfig(sequence=True))
    omega = dataclasses.replace(teacher_terminal_set(teacher), lqr_steps=request.param)
    policy = sequence_policy(bicycle)
    out = tmp_path_factory.mktemp("safety_c")
    export_safety_c(policy, bicycle, omega, out)
    return teacher, omega, policy, out


def build(out):
    lib = out / "libampc_safety.so"
    subprocess.run([GCC, "-O2", "-shared", "-fPIC", "-o", str(lib), "ampc_policy.c", "ampc_model.c",
                    "ampc_safety.c", "-lm"], cwd=out, check=True, capture_output=True, text=True)
    return ctypes.CDLL(str(lib))


def test_flat_policy_is_the_sequence(bicycle, rng):
    policy = sequence_policy(bicycle)
    x = rng.uniform(-1, 1, (50, 4))
    flat = flat_policy(policy).act(x).reshape(50, HORIZON, 2)
    np.testing.assert_allclose(flat, policy.predict_sequence(x), atol=1e-6)
    np.testing.assert_allclose(policy.act(x), policy.predict_sequence(x)[:, 0], atol=1e-6)
    with pytest.raises(AmpcError, match="sequence policy"):
        flat_policy(Policy.from_plant(bicycle, hidden=(8,)))


def test_refuses_to_overwrite(setup, bicycle):
    teacher, omega, policy, out = setup
    assert sorted(p.name for p in out.iterdir() if p.name in SAFETY_C_FILES) == sorted(SAFETY_C_FILES)
    with pytest.raises(AmpcError, match="already holds"):
        export_safety_c(policy, bicycle, omega, out)


@needs_gcc
def test_c_check_equals_python_check(setup, bicycle):
    """Closed-loop episodes whose candidates are the MPC's sequences with noise of several sizes
    (some accepted, some refused by each check): C and Python take the same decisions, apply the
    same controls and hold the same sequences."""
    teacher, omega, _, out = setup
    lib = build(out)
    dbl = ctypes.POINTER(ctypes.c_double)
    lib.ampc_safe_check.argtypes = [dbl, dbl, dbl]
    lib.ampc_safe_decide.argtypes = [ctypes.c_void_p, dbl, dbl, dbl]
    state = ctypes.create_string_buffer(8 * (HORIZON * 2 + 8) + 64)
    lib.ampc_safe_init.argtypes = [ctypes.c_void_p]
    as_ptr = lambda a: a.ctypes.data_as(dbl)  # noqa: E731
    rng = np.random.default_rng(4)
    decisions, codes_seen, fails_seen = 0, set(), set()
    for episode in range(6):
        x = rng.uniform(bicycle.state_low, bicycle.state_high) * 0.9
        box = [None]
        py = SafeSequencePolicy(predict=lambda _x: box[0], plant=bicycle, terminal=omega)
        lib.ampc_safe_init(state)
        for step in range(25):
            cand = teacher.label(x[None]).sequence.copy()
            noise = rng.choice([0.0, 0.0, 0.05, 1.0, 20.0])
            cand = cand + noise * rng.standard_normal(cand.shape)
            if rng.random() < 0.05:
                cand[0, rng.integers(HORIZON), 0] = np.nan
            box[0] = cand
            d = py.decide(x[None])
            u_c = np.zeros(2)
            xt = np.zeros(4)
            flat = np.ascontiguousarray(cand[0].ravel())
            fails = lib.ampc_safe_check(as_ptr(np.ascontiguousarray(x)), as_ptr(flat), as_ptr(xt))
            code = lib.ampc_safe_decide(state, as_ptr(np.ascontiguousarray(x)), as_ptr(flat), as_ptr(u_c))
            expected = 0 if d.accepted[0] else (1 if d.fallback[0] else 2)
            assert code == expected, (episode, step)
            assert (fails == 0) == bool(d.accepted[0])
            assert bool(fails & 1) == bool(d.failed["controls"][0])
            if np.all(np.isfinite(cand)):
                assert bool(fails & 2) == bool(d.failed["states"][0])
                assert bool(fails & 4) == bool(d.failed["terminal"][0])
            np.testing.assert_allclose(u_c, d.controls[0], rtol=0, atol=1e-12)
            plan = np.frombuffer(state.raw[: 8 * HORIZON * 2], dtype=np.float64)
            if py._has_plan[0]:
                np.testing.assert_allclose(plan, py._plan[0].ravel(), rtol=0, atol=1e-9)
            codes_seen.add(code)
            fails_seen.add(fails)
            decisions += 1
            x = bicycle.step(x[None], d.controls)[0]
    assert decisions == 150
    assert codes_seen == {0, 1, 2}  # every kind of decision was compared
    assert {f & 1 for f in fails_seen} == {0, 1} and {f & 2 for f in fails_seen} == {0, 2}
    assert {f & 4 for f in fails_seen} == {0, 4}


@needs_gcc
def test_safe_step_runs_network_and_check(setup, bicycle):
    teacher, omega, policy, out = setup
    lib = build(out)
    flt = ctypes.POINTER(ctypes.c_float)
    lib.ampc_safe_step.argtypes = [flt, flt]
    lib.ampc_safe_reset()
    x = np.zeros(4)
    py = SafeSequencePolicy(predict=policy.predict_sequence, plant=bicycle, terminal=omega)
    for _ in range(10):
        xf = np.ascontiguousarray(x, dtype=np.float32)
        u = np.zeros(2, dtype=np.float32)
        code = lib.ampc_safe_step(xf.ctypes.data_as(flt), u.ctypes.data_as(flt))
        d = py.decide(xf.astype(float)[None])
        assert code == (0 if d.accepted[0] else 1 if d.fallback[0] else 2)
        np.testing.assert_allclose(u, d.controls[0], atol=1e-4)
        x = bicycle.step(xf.astype(float)[None], u.astype(float)[None])[0]
