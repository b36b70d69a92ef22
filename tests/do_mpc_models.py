"""The small do-mpc models and MPCs the do-mpc tests share (``tests/teacher/test_do_mpc.py`` and
``tests/examples/test_do_mpc_tutorial.py``): a damped oscillator with one input, optionally with
a time-varying parameter, an uncertain parameter or an algebraic state in it.

do-mpc is imported inside the functions: a test module calls ``pytest.importorskip("do_mpc")``
first, so that without the optional extra its tests are skipped rather than failing to import.
"""

from __future__ import annotations

import contextlib
import io
import warnings

import casadi as ca
import numpy as np


@contextlib.contextmanager
def quiet():
    """do-mpc's prints and warnings (set-up, IPOPT's banner) kept out of the test output."""
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def small_model(*, tvp: bool = False, p: bool = False, z: bool = False, discrete: bool = False,
                symvar_type: str = "SX"):
    """A damped oscillator ``pos, vel`` with one input ``force``; ``tvp`` / ``p`` make its damping a
    time-varying or an uncertain parameter, ``z`` its acceleration an algebraic state ``acc``."""
    import do_mpc

    model = do_mpc.model.Model("discrete" if discrete else "continuous", symvar_type)
    pos = model.set_variable("_x", "pos")
    vel = model.set_variable("_x", "vel")
    force = model.set_variable("_u", "force")
    damping = 0.5
    if tvp:
        damping = model.set_variable("_tvp", "damping")
    if p:
        damping = model.set_variable("_p", "damping")
    if discrete:
        model.set_rhs("pos", pos + 0.1 * vel)
        model.set_rhs("vel", vel + 0.1 * (-pos - damping * vel + force))
    else:
        model.set_rhs("pos", vel)
        if z:
            acc = model.set_variable("_z", "acc")
            model.set_rhs("vel", acc)
            model.set_alg("acc", acc - (-pos - damping * vel + ca.sin(pos) + force))
        else:
            model.set_rhs("vel", -pos - damping * vel + ca.sin(pos) + force)
    model.setup()
    return model


def small_mpc(model, *, rterm: bool = False, setup: bool = True, u_bounds: bool = True,
              p_values: tuple[float, ...] = (0.5,)):
    """A 10-step MPC of :func:`small_model` (``t_step`` 0.1, ``force`` in [-1, 1] unless
    ``u_bounds`` is False, ``vel <= 1.5``); ``rterm`` penalises input changes, ``p_values`` are the
    uncertain damping's values (one each: a fixed value)."""
    import do_mpc

    mpc = do_mpc.controller.MPC(model)
    mpc.set_param(n_horizon=10, t_step=0.1, store_full_solution=False)
    mpc.settings.supress_ipopt_output()
    x = model.x
    mpc.set_objective(mterm=x["pos"] ** 2 + x["vel"] ** 2,
                      lterm=x["pos"] ** 2 + 0.1 * x["vel"] ** 2 + 0.2 * model.u["force"] ** 2)
    mpc.set_rterm(force=0.1 if rterm else 0.0)
    if u_bounds:
        mpc.bounds["lower", "_u", "force"] = -1.0
        mpc.bounds["upper", "_u", "force"] = 1.0
    mpc.bounds["upper", "_x", "vel"] = 1.5
    if "damping" in model.tvp.keys():
        template = mpc.get_tvp_template()
        template["_tvp", :, "damping"] = 0.5
        mpc.set_tvp_fun(lambda t: template)
    if "damping" in model.p.keys():
        mpc.set_uncertainty_values(damping=np.array(p_values))
    with quiet():
        if setup:
            mpc.setup()
    return mpc
