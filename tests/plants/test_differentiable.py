"""The PyTorch translation of a plant's CasADi functions: same numbers, correct gradients."""

import casadi as ca
import numpy as np
import pytest
import torch

from ampc.errors import AmpcError
from ampc.plants import load_plant
from ampc.plants.differentiable import BINARY, UNARY, TorchFunction, torch_step

PLANTS = ("bicycle", "double_integrator", "examples.pendulum_cart:make_plant")


def random_batch(plant, rng, n=500):
    centre = plant.state_box.mean(axis=1)
    half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    x = centre + rng.uniform(-1.5, 1.5, size=(n, plant.nx)) * half  # inside and outside the box
    u = rng.uniform(plant.u_low * 1.2, plant.u_high * 1.2, size=(n, plant.nu))
    return x, u


@pytest.mark.parametrize("name", PLANTS)
def test_step_matches_plant_step_in_float64(name, rng):
    plant = load_plant(name)
    step = torch_step(plant)
    x, u = random_batch(plant, rng)
    expected = plant.step(x, u)
    got = step(torch.tensor(x), torch.tensor(u))
    assert got.dtype == torch.float64 and got.shape == (len(x), plant.nx)
    np.testing.assert_allclose(got.numpy(), expected, rtol=0, atol=1e-10)
    assert np.abs(expected - x).max() > 1e-2  # the step moved the states: the comparison means something


@pytest.mark.parametrize("name", PLANTS)
def test_gradient_matches_finite_differences(name, rng):
    plant = load_plant(name)
    step = torch_step(plant)
    x, u = random_batch(plant, rng, n=3)
    x = torch.tensor(x, requires_grad=True)
    u = torch.tensor(u * 0.5, requires_grad=True)  # away from any kink
    weights = torch.tensor(rng.standard_normal((3, plant.nx)))

    def scalar(xx, uu):  # three steps of the closed composition: gradients chain through RK4
        for _ in range(3):
            xx = step(xx, uu)
        return (weights * xx).sum()

    gx, gu = torch.autograd.grad(scalar(x, u), (x, u))
    h = 1e-6
    for var, grad in ((x, gx), (u, gu)):
        fd = np.zeros(var.shape)
        base = var.detach().clone()
        for idx in np.ndindex(*var.shape):
            plus, minus = base.clone(), base.clone()
            plus[idx] += h
            minus[idx] -= h
            args = (plus, u.detach()) if var is x else (x.detach(), plus)
            args_m = (minus, u.detach()) if var is x else (x.detach(), minus)
            fd[idx] = (scalar(*args).item() - scalar(*args_m).item()) / (2 * h)
        np.testing.assert_allclose(grad.numpy(), fd, rtol=1e-6, atol=1e-7)
    # and the Jacobian of one step is the plant's own (CasADi) linearisation
    x0, u0 = np.zeros(plant.nx), np.zeros(plant.nu)
    a, b = torch.autograd.functional.jacobian(lambda xx, uu: step(xx[None], uu[None])[0],
                                              (torch.tensor(x0), torch.tensor(u0)))
    a_ref, b_ref = plant.linearise(x0, u0)
    np.testing.assert_allclose(a.numpy(), a_ref, atol=1e-12)
    np.testing.assert_allclose(b.numpy(), b_ref, atol=1e-12)


def test_every_supported_operation_matches_casadi(rng):
    x = ca.SX.sym("x", 3)
    a, b, c = x[0], x[1], x[2]
    exprs = [
        a + b, a - b, a * b, a / b, ca.power(ca.fabs(a) + 0.5, b), ca.constpow(a, 3), ca.sqrt(ca.fabs(a)), a**2, 2 * a,
        ca.exp(a), ca.log(ca.fabs(a) + 1), ca.sin(a), ca.cos(a), ca.tan(0.3 * a), ca.asin(0.4 * ca.tanh(a)),
        ca.acos(0.4 * ca.tanh(b)), ca.atan(a), a < b, a <= b, a == ca.floor(a), a != b, ca.logic_not(a > 0),
        ca.logic_and(a > 0, b > 0), ca.logic_or(a > 0, b > 0), ca.floor(a), ca.ceil(a), ca.fmod(a, b),
        ca.fabs(a), ca.sign(a), ca.copysign(a, b), ca.if_else(c > 0, a, b), ca.erf(a), ca.fmin(a, b),
        ca.fmax(a, b), 1 / a, ca.sinh(a), ca.cosh(a), ca.tanh(a), ca.asinh(a), ca.acosh(ca.fabs(a) + 1),
        ca.atanh(0.5 * ca.tanh(a)), ca.atan2(a, b), ca.erfinv(0.5 * ca.tanh(a)), ca.log1p(ca.fabs(a)),
        ca.expm1(a), ca.hypot(a, b), ca.remainder(a, b), -a, 3.5 + 0 * a,
    ]
    f = ca.Function("many", [x], [ca.vertcat(*exprs)])
    ops = {f.instruction_id(k) for k in range(f.n_instructions())}
    assert len(ops & (set(UNARY) | set(BINARY))) >= 40  # the expressions exercise most of the table
    pts = rng.uniform(-2, 2, size=(200, 3))
    expected = np.asarray(f(pts.T)).T
    got = TorchFunction(f)(torch.tensor(pts)).numpy()
    # CasADi's erfinv is a series approximation (~1e-11); every other operation agrees to rounding
    approx = [i for i, e in enumerate(exprs) if "erfinv" in str(e)]
    assert len(approx) == 1
    exact = [i for i in range(len(exprs)) if i not in approx]
    np.testing.assert_allclose(got[:, exact], expected[:, exact], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[:, approx], expected[:, approx], rtol=0, atol=1e-10)


def test_mx_function_is_expanded_and_sparse_outputs_are_dense():
    x = ca.MX.sym("x", 2)
    f = ca.Function("g", [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.MX(1, 1), x[0]), x.T @ x])
    tf = TorchFunction(f)
    out, sq = tf(torch.tensor([[0.5, 2.0], [1.0, -1.0]], dtype=torch.float64))
    np.testing.assert_allclose(out.numpy(), [[np.sin(0.5) * 2, 0, 0.5], [np.sin(1.0) * -1, 0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(sq.numpy(), [[4.25], [2.0]], atol=1e-15)
    one = tf(torch.tensor([0.5, 2.0], dtype=torch.float64))[0]  # a single point, no batch axis
    assert one.shape == (3,)


def test_unsupported_operation_is_named():
    x = ca.MX.sym("x", 2)
    lut = ca.interpolant("lut", "linear", [np.linspace(0, 1, 5)], np.linspace(0, 1, 5) ** 2)
    f = ca.Function("uses_lut", [x], [lut(x[0]) + x[1]])
    with pytest.raises(AmpcError, match="uses_lut.*OP_CALL"):
        TorchFunction(f)
    y = ca.SX.sym("y")
    g = ca.Function("norm", [y], [ca.mmax(ca.vertcat(y, 2 * y))])  # expands to elementwise fmax: fine
    assert TorchFunction(g)(torch.tensor([[3.0]], dtype=torch.float64)).item() == 6.0


def test_wrong_input_shape_is_a_clear_error(bicycle):
    step = torch_step(bicycle)
    with pytest.raises(AmpcError, match="4 element"):
        step(torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64))
