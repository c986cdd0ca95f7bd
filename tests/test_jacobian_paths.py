"""How the implicit methods get their Jacobians (torch.func, reverse passes, the user's jac) and
evaluate several stages in one call, and that each path gives the same solution."""

import pytest
import torch

import node_rl
from node_rl.solvers.implicit.jacobian import REVERSE_PASSES, TORCH_FUNC, USER, func_row_jacobians, row_jacobians
from problems import Counted
from stiff_problems import VAN_DER_POL_Y0, van_der_pol

F64 = torch.float64
IMPLICIT_ADAPTIVE = ["radau5", "kvaerno5", "kvaerno3"]


def test_torch_func_and_reverse_passes_give_the_same_row_jacobians():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.Tanh(), torch.nn.Linear(16, 6)).double()
    field = lambda t, y: net(y) * torch.cos(t) - 3.0 * y
    t, y = torch.rand(5, 1, dtype=F64), torch.randn(5, 6, dtype=F64)
    by_func = func_row_jacobians(field, t, y)
    by_passes, _ = row_jacobians(field, t, y)
    assert by_func.shape == (5, 6, 6)
    torch.testing.assert_close(by_func, by_passes, rtol=1e-12, atol=1e-14)
    # Against torch.autograd.functional.jacobian of one row: an independent computation.
    row = torch.autograd.functional.jacobian(lambda state: field(t[2:3], state[None])[0], y[2])
    torch.testing.assert_close(by_func[2], row, rtol=1e-12, atol=1e-14)


class _Square(torch.autograd.Function):
    """An old-style custom Function (no setup_context): torch.func cannot transform it, autograd can."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return x * x

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return 2 * x * grad


def _custom_function_field(t, y):
    return -y * torch.stack([_Square.apply(y[..., 0]), y[..., 1], _Square.apply(y[..., 2]), y[..., 3]], dim=-1)


@pytest.mark.parametrize("method", IMPLICIT_ADAPTIVE)
def test_a_func_that_vmap_cannot_trace_falls_back_to_reverse_passes(method):
    # Four components: at three or fewer the reverse passes serve anyway (they cost less there).
    t = torch.tensor([0.0, 2.0], dtype=F64)
    y0 = torch.tensor([1.0, 0.5, 2.0, 1.0], dtype=F64)
    plain = lambda t, y: -y * torch.stack([y[..., 0] ** 2, y[..., 1], y[..., 2] ** 2, y[..., 3]], dim=-1)
    fallback, fallback_stats = node_rl.solve(_custom_function_field, y0, t, method, rtol=1e-8, atol=1e-10,
                                             return_stats=True)
    traced, traced_stats = node_rl.solve(plain, y0, t, method, rtol=1e-8, atol=1e-10, return_stats=True)
    assert fallback_stats.jacobian_path == REVERSE_PASSES and traced_stats.jacobian_path == TORCH_FUNC
    assert fallback_stats.jacobians > 0
    torch.testing.assert_close(fallback, traced, rtol=1e-10, atol=1e-12)
    # y' = -y^3 gives 1/y^2 = 1/y0^2 + 2t, y' = -y^2 gives 1/y = 1/y0 + t.
    exact = torch.tensor([1 / 5 ** 0.5, 0.25, 1 / 4.25 ** 0.5, 1 / 3], dtype=F64)
    torch.testing.assert_close(fallback[-1], exact, rtol=1e-6, atol=1e-8)


def test_the_fallback_also_serves_gradients():
    theta = torch.tensor(0.7, dtype=F64, requires_grad=True)
    field = lambda t, y: -theta * _Square.apply(y) / y
    ys, stats = node_rl.solve(field, torch.ones(4, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "kvaerno5",
                              rtol=1e-10, atol=1e-12, return_stats=True)
    (grad,) = torch.autograd.grad(ys[-1].sum(), (theta,))
    assert stats.jacobian_path == REVERSE_PASSES
    assert float(grad) == pytest.approx(-4 * torch.exp(torch.tensor(-0.7, dtype=F64)).item(), rel=1e-7)


def test_small_states_take_the_reverse_passes_from_the_start():
    ys, stats = node_rl.solve(van_der_pol(10.0), torch.tensor(VAN_DER_POL_Y0, dtype=F64),
                              torch.tensor([0.0, 5.0], dtype=F64), "radau5", return_stats=True)
    assert stats.jacobian_path == REVERSE_PASSES and stats.jacobians > 0


def test_a_user_jac_is_reported():
    mu = 50.0
    jac = lambda t, y: torch.tensor([[0.0, 1.0], [-2 * mu * y[0] * y[1] - 1, mu * (1 - y[0] ** 2)]], dtype=F64)
    t = torch.tensor([0.0, 10.0], dtype=F64)
    with_jac, stats = node_rl.solve(van_der_pol(mu), torch.tensor(VAN_DER_POL_Y0, dtype=F64), t, "kvaerno5",
                                    rtol=1e-7, atol=1e-10, options={"jac": jac}, return_stats=True)
    autograd = node_rl.solve(van_der_pol(mu), torch.tensor(VAN_DER_POL_Y0, dtype=F64), t, "kvaerno5", rtol=1e-7,
                             atol=1e-10)
    assert stats.jacobian_path == USER
    torch.testing.assert_close(with_jac, autograd, rtol=1e-8, atol=1e-10)


def test_radau5_evaluates_its_three_stages_in_one_call_where_func_broadcasts():
    field = Counted(van_der_pol(100.0))
    _, stats = node_rl.solve(field, torch.tensor(VAN_DER_POL_Y0, dtype=F64), torch.tensor([0.0, 50.0], dtype=F64),
                             "radau5", rtol=1e-6, atol=1e-8, return_stats=True)
    # nfe counts stage evaluations; most of them came three to a call.
    assert field.calls < 0.5 * int(stats.nfe)


def test_a_func_that_mixes_a_leading_dimension_is_evaluated_stage_by_stage():
    # -sum(y) y on a 1-D state: stacking the stages would sum over all of them at once.
    field = Counted(lambda t, y: -y.sum() * y)
    ys, stats = node_rl.solve(field, torch.ones(2, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "radau5",
                              rtol=1e-9, atol=1e-12, return_stats=True)
    # s = y1 + y2 obeys s' = -s^2, s(0) = 2: y1 = y2 = 1 / (1 + 2t).
    torch.testing.assert_close(ys[-1], torch.full((2,), 1 / 3, dtype=F64), rtol=1e-7, atol=0)
    assert field.calls >= int(stats.nfe) - 1


# -- options["jvp"]: Newton-Krylov, no Jacobian matrix ---------------------------------------------

def _linear_system(dim=12, seed=0):
    """A stiff linear system, eigenvalues -1 to -1e3 in a random basis, and its exact solution."""
    generator = torch.Generator().manual_seed(seed)
    basis, _ = torch.linalg.qr(torch.randn(dim, dim, generator=generator, dtype=F64))
    matrix = (basis * -torch.logspace(0, 3, dim, dtype=F64)) @ basis.T
    y0 = torch.randn(3, dim, generator=generator, dtype=F64)
    return matrix, y0, (torch.linalg.matrix_exp(matrix * 0.5) @ y0.T).T


@pytest.mark.parametrize("method,rtol", [("kvaerno5", 1e-8)])  # kvaerno3 shares the code (esdirk.py)
def test_a_user_jvp_solves_the_newton_systems_by_gmres(method, rtol):
    matrix, y0, exact = _linear_system()
    calls = []

    def jvp(t, y, v):
        calls.append(tuple(v.shape))
        return v @ matrix.T

    ys, stats = node_rl.solve(lambda t, y: y @ matrix.T, y0, torch.tensor([0.0, 0.5], dtype=F64), method,
                              rtol=rtol, atol=rtol * 1e-2, options={"jvp": jvp}, return_stats=True)
    factored = node_rl.solve(lambda t, y: y @ matrix.T, y0, torch.tensor([0.0, 0.5], dtype=F64), method,
                             rtol=rtol, atol=rtol * 1e-2)
    assert stats.jacobian_path == "jvp" and stats.jacobians == len(calls) > 0
    assert set(calls) == {(3, 12)}  # batched, in func's shapes
    torch.testing.assert_close(ys[-1], exact, rtol=100 * rtol, atol=rtol)
    torch.testing.assert_close(ys, factored, rtol=100 * rtol, atol=rtol)


@pytest.mark.parametrize("mode", [None, "backsolve", "checkpoint"])
def test_gradients_with_a_user_jvp_are_those_of_the_factored_solve(mode):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 12), torch.nn.Tanh(), torch.nn.Linear(12, 6)).double()
    field = lambda t, y: net(y) - 80.0 * y

    first, second = net[0], net[2]

    def jvp(t, y, v):  # by hand: W2 (sech^2(W1 y + b1) * (W1 v)) - 80 v
        slope = 1 - torch.tanh(first(y)) ** 2
        return (slope * (v @ first.weight.T)) @ second.weight.T - 80.0 * v

    y0 = torch.randn(4, 6, dtype=F64)
    grads = []
    for options in ({"jvp": jvp}, {}):
        ys = node_rl.solve(field, y0, torch.tensor([0.0, 0.3], dtype=F64), "kvaerno5", rtol=1e-9, atol=1e-11,
                           adjoint=mode, adjoint_params=tuple(net.parameters()), options=options)
        grads.append(torch.autograd.grad(ys[-1].square().sum(), list(net.parameters())))
    for with_jvp, factored in zip(*grads):
        torch.testing.assert_close(with_jvp, factored, rtol=1e-6, atol=1e-9)


def test_jvp_is_refused_where_it_cannot_serve():
    args = (lambda t, y: -y, torch.ones(2, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match=r"radau5 does not take options \['jvp'\]"):
        node_rl.solve(*args, "radau5", options={"jvp": lambda t, y, v: -v})
    with pytest.raises(ValueError, match="not both"):
        node_rl.solve(*args, "kvaerno5", options={"jvp": lambda t, y, v: -v, "jac": lambda t, y: -torch.eye(2)})
    with pytest.raises(TypeError, match=r"options\['jvp'\] must be callable"):
        node_rl.solve(*args, "kvaerno5", options={"jvp": 3})
    with pytest.raises(ValueError, match=r"returned \(3,\), expected a tensor shaped like y, \(2,\)"):
        node_rl.solve(*args, "kvaerno5", options={"jvp": lambda t, y, v: torch.zeros(3, dtype=F64)})
