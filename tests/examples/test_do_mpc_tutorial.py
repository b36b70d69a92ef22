"""The do-mpc tutorial (docs/tutorials/do-mpc.md) against the code: its from_do_mpc call is the
example's (examples/cstr_do_mpc.py), its deployment snippets (NumPy runtime, ONNX, C) feed back
the previous control as ampc's closed loop does, and its error messages are the ones raised."""

from __future__ import annotations

import contextlib
import io
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("do_mpc")

from ampc.teacher import TeacherError, from_do_mpc  # noqa: E402
from tests.do_mpc_models import quiet, small_model, small_mpc  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "tutorials" / "do-mpc.md"
pytestmark = pytest.mark.xdist_group("do-mpc-tutorial")


def blocks(lang: str) -> list[str]:
    """The page's fenced code blocks of one language, in order."""
    return re.findall(rf"```{lang}\n(.*?)```", PAGE.read_text(), re.S)


def block(lang: str, containing: str) -> str:
    found = [b for b in blocks(lang) if containing in b]
    assert len(found) == 1, f"{len(found)} {lang} blocks of {PAGE.name} contain {containing!r}"
    return found[0]


@pytest.fixture(scope="module")
def teacher():
    from examples.cstr_do_mpc import make_teacher

    with quiet():
        return make_teacher()


@pytest.fixture(scope="module")
def policy_dir(teacher, tmp_path_factory):
    """A small untrained policy of the CSTR teacher's plant, saved as a run's policy/ folder."""
    from ampc.policy import Policy, save_policy

    run = tmp_path_factory.mktemp("run")
    save_policy(Policy.from_plant(teacher.plant, hidden=(16, 16), seed=0), run / "policy")
    return run


# ---------------------------------------------------------------------- section 1: the wrap
def test_the_pages_from_do_mpc_call_is_the_examples(teacher):
    namespace: dict = {}
    with quiet():
        exec(block("python", "template_mpc(template_model())"), namespace)  # noqa: S102
    assert namespace["teacher"].fingerprint() == teacher.fingerprint()
    assert namespace["teacher"].plant.describe() == teacher.plant.describe()


def test_the_printed_values(teacher):
    assert teacher.plant.state_names == ("C_a", "C_b", "T_R", "T_K", "F_prev", "Q_dot_prev")
    assert teacher.input_rate and teacher.plant.base_nx == 4
    np.testing.assert_array_equal(teacher.plant.state_box[4:], teacher.plant.control_bounds)
    labels = teacher.label(np.array([[0.8, 0.5, 120.0, 120.0, 50.0, -4000.0]]))
    assert list(labels.status) == ["ok"] and list(labels.solver) == ["do-mpc:ipopt"]
    np.testing.assert_allclose(labels.controls, [[5.0, -928.931]], atol=2e-3)


def test_the_options_the_page_names_exist():
    import inspect

    names = set(inspect.signature(from_do_mpc).parameters) - {"plant_options"}
    assert names == {"mpc", "state_box", "name", "control_bounds", "substeps", "state_units", "control_units",
                     "params"}
    text = PAGE.read_text()
    for name in names | {"target_centre", "target_set", "description"}:
        assert f"`{name}`" in text, name
    from dataclasses import fields

    from ampc.plants import Plant

    assert {"target_centre", "target_set", "description"} <= {f.name for f in fields(Plant)}


# ---------------------------------------------------------------------- section 3: u_prev in deployment
def test_feeding_back_the_applied_control_is_ampcs_closed_loop(teacher, policy_dir):
    """The page's deployment rule (x, then the control applied at the previous step) on the model's
    own plant equals ampc's closed loop on the augmented plant, with the NumPy and ONNX runtimes."""
    import ampc.runtime
    from ampc.sim import rollout

    base = teacher.problem.plant
    start = np.array([0.8, 0.5, 120.0, 120.0, 50.0, -4000.0])
    expected = rollout(ampc.runtime.load(policy_dir, backend="numpy").act, teacher.plant, start[None], 5)
    for backend in ("numpy", "onnx"):
        if backend == "onnx":
            pytest.importorskip("onnxruntime")
        policy = ampc.runtime.load(policy_dir, backend=backend)
        x, u_prev, applied = start[:4], start[4:], []
        for _ in range(5):
            u = policy.act(np.concatenate([x, u_prev]))
            applied.append(u)
            x = base.step(x[None], u[None])[0]
            u_prev = u
        np.testing.assert_allclose(applied, expected.controls[0], rtol=0, atol=1e-3 if backend == "onnx" else 1e-9)
        np.testing.assert_allclose(x, expected.states[0, -1, :4], rtol=1e-6, atol=1e-6)


def test_the_runtime_snippet_runs_and_forgetting_u_prev_is_one_line(policy_dir):
    import ampc.runtime
    from ampc.runtime import PolicyError

    code = block("python", 'ampc.runtime.load("runs/cstr-do-mpc"').replace("runs/cstr-do-mpc", str(policy_dir))
    namespace: dict = {}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(code, namespace)  # noqa: S102
    assert namespace["u"].shape == (2,)
    policy = ampc.runtime.load(policy_dir, backend="numpy")
    with pytest.raises(PolicyError) as err:
        policy.act(np.array([0.8, 0.5, 120.0, 120.0]))
    assert f"`{err.value}`" in PAGE.read_text()


def test_the_onnx_snippet_runs(policy_dir):
    pytest.importorskip("onnxruntime")
    code = block("python", "InferenceSession").replace("build/cstr-onnx", str(policy_dir / "policy"))
    namespace: dict = {}
    exec(code, namespace)  # noqa: S102
    assert namespace["u"].shape == (2,)


STUB_C = """
#include <stdio.h>
#include <stdlib.h>
#include "ampc_policy.h"
void control_loop(void);
static const float xs[3][4] = {{0.8f, 0.5f, 120.0f, 120.0f}, {0.9f, 0.55f, 121.0f, 119.0f}, {1.0f, 0.6f, 122.0f, 118.0f}};
static int calls;
void measure(float x[]) { int i; for (i = 0; i < 4; ++i) x[i] = xs[calls][i]; }
void apply(const float u[AMPC_NU]) { printf("%.9g %.9g\\n", u[0], u[1]); if (++calls == 3) exit(0); }
int main(void) { control_loop(); return 1; }
"""


def test_the_c_snippet_feeds_back_the_previous_control(policy_dir, tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    from ampc.export import export_policy
    import ampc.runtime

    export_policy(policy_dir, tmp_path, format="c")
    (tmp_path / "snippet.c").write_text(block("c", "control_loop"))
    (tmp_path / "stub.c").write_text(STUB_C)
    exe = tmp_path / "loop"
    subprocess.run([cc, "-O2", "-Wall", "-Wextra", "-Werror", "-std=c99", "-pedantic-errors", "-o", str(exe),
                    "snippet.c", "stub.c", "ampc_policy.c"], cwd=tmp_path, check=True, timeout=120)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True, timeout=30).stdout
    got = np.array([[float(v) for v in line.split()] for line in out.splitlines()])
    policy, u_prev, want = ampc.runtime.load(policy_dir, backend="numpy"), np.array([50.0, -4000.0]), []
    for x in ([0.8, 0.5, 120.0, 120.0], [0.9, 0.55, 121.0, 119.0], [1.0, 0.6, 122.0, 118.0]):
        u_prev = policy.act(np.concatenate([x, u_prev]))
        want.append(u_prev)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-2)  # float32 C against float64 NumPy


# ---------------------------------------------------------------------- section 5: the errors
def _mpc(kind: str = "", *, setup: bool = True, bounds: bool = True, p_values=(0.5, 0.4, 0.6)):
    """The shared small MPC, with an input-rate term, of a model with a ``tvp``, a ``p`` or a ``z``."""
    model = small_model(tvp=kind == "tvp", p=kind == "p", z=kind == "z")
    return small_mpc(model, rterm=True, setup=setup, u_bounds=bounds, p_values=p_values)


BOX = [[-1.0, 1.0], [-1.0, 1.0]]
CASES = {
    "tvp": lambda: from_do_mpc(_mpc("tvp"), state_box=BOX),
    "uncertain": lambda: from_do_mpc(_mpc("p"), state_box=BOX),
    "algebraic": lambda: from_do_mpc(_mpc("z"), state_box=BOX),
    "not set up": lambda: from_do_mpc(_mpc(setup=False), state_box=BOX),
    "unbounded input": lambda: from_do_mpc(_mpc(bounds=False), state_box=BOX),
    "box size": lambda: from_do_mpc(_mpc(), state_box=[[-1, 1]] * 3),
    "box order": lambda: from_do_mpc(_mpc(), state_box=[[1, -1], [-1, 1]]),
    "units": lambda: from_do_mpc(_mpc(), state_box=BOX, state_units=["m"]),
    "params name": lambda: from_do_mpc(_mpc("p", p_values=(0.5,)), state_box=BOX, params={"dampin": 1.0}),
    "infinite control bounds": lambda: from_do_mpc(_mpc(bounds=False), state_box=BOX,
                                                   control_bounds=[[-np.inf, 1.0]]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_pages_error_messages_are_the_raised_ones(case):
    from ampc.errors import AmpcError

    with pytest.raises(AmpcError) as err:
        CASES[case]()
    assert f"`{err.value}`" in PAGE.read_text(), f"{case}: {err.value}"


def test_an_unknown_plant_option_is_one_line():
    with pytest.raises(TeacherError, match=r"^from_do_mpc: .*unexpected keyword argument 'target'"):
        from_do_mpc(_mpc(), state_box=BOX, target=1)


def test_one_uncertain_value_is_accepted():
    teacher = from_do_mpc(_mpc("p", p_values=(0.5,)), state_box=BOX)
    assert teacher.label(np.array([[0.5, 0.0, 0.0]])).success.all()


def test_labelling_without_u_prev_is_the_pages_message(teacher):
    with pytest.raises(TeacherError) as err:
        teacher.label(np.zeros((1, 4)))
    assert f"`{err.value}`" in PAGE.read_text()
