"""The three gradient modes: gradcheck, agreement with backprop, analytic gradients, memory."""

import numpy as np
import pytest
import scipy.linalg
import torch

import node_rl
from node_rl import solvers

F64 = torch.float64
T01 = torch.tensor([0.0, 0.5, 1.0], dtype=F64)


class MLPField(torch.nn.Module):
    def __init__(self, dim=3, hidden=8):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(dim + 1, hidden), torch.nn.Tanh(),
                                       torch.nn.Linear(hidden, dim)).double()

    def forward(self, t, y):
        # Time enters through an input column; t may be 0-d or (B, 1) for per-sample methods.
        t_column = (t * torch.ones_like(y[..., :1]))
        return self.net(torch.cat([y, t_column], dim=-1))


def _controls(name):
    record = solvers.info(name)
    if record.adaptive:
        # Tight enough that both gradients are within 1e-7 of the exact one; second-order
        # methods would need ~1e5 steps for that, so they run looser (see GRADIENT_BOUND).
        return dict(rtol=1e-7, atol=1e-9) if record.order <= 2 else dict(rtol=1e-10, atol=1e-12)
    # Backsolve integrates the continuous adjoint, which matches the discrete gradient to O(h^p).
    steps_per_unit = {1: 400, 2: 800}.get(record.order, 200)
    if record.backend == "torchdiffeq":
        return dict(step_size=1.0 / steps_per_unit)
    return dict(options={"steps": steps_per_unit // 2})


def _gradients(name, mode, controls):
    field = MLPField()
    y0 = torch.tensor([[0.3, -0.2, 0.5], [1.0, 0.1, -0.4]], dtype=F64, requires_grad=True)
    ys = node_rl.solve(field, y0, T01, name, adjoint=mode, **controls)
    loss = (ys[1:] ** 2).sum() + ys[-1, :, 0].sum()
    grads = torch.autograd.grad(loss, (y0, *field.parameters()))
    return torch.cat([g.flatten() for g in grads])


# Plain torchdiffeq names (dopri8, ...) are the torchdiffeq:<name> methods themselves; testing both adds nothing.
# The in-house dopri5, bosh3 and tsit5 are methods of their own.
GRADIENT_METHODS = [n for n in solvers.available() if "checkpoint" in solvers.info(n).adjoint_modes
                    and n != "torchdiffeq:explicit_adams"
                    and not (solvers.info(n).backend == "torchdiffeq" and f"torchdiffeq:{n}" in solvers.available())]


def _gradient_bound(name):
    # Low-order adaptive methods: the looser tolerances above, and torchdiffeq's low-order
    # interpolant at the outputs (checkpointing restarts at each output, backprop interpolates).
    record = solvers.info(name)
    return 1e-5 if record.adaptive and record.order <= 3 else 1e-6


@pytest.mark.parametrize("mode", ["backsolve", "checkpoint"])
@pytest.mark.parametrize("name", GRADIENT_METHODS)
def test_adjoint_modes_agree_with_backprop(name, mode):
    controls = _controls(name)
    if solvers.info(name).order == 1 and mode == "backsolve":
        pytest.skip("first order: see test_euler_backsolve_converges_to_backprop_at_first_order")
    reference = _gradients(name, None, controls)
    got = _gradients(name, mode, controls)
    relative = float((got - reference).norm() / reference.norm())
    assert relative <= _gradient_bound(name), f"{name} {mode}: relative difference {relative:.2e}"


def test_euler_backsolve_converges_to_backprop_at_first_order():
    gaps = []
    for steps in (200, 400):
        controls = dict(options={"steps": steps})
        reference, got = _gradients("euler", None, controls), _gradients("euler", "backsolve", controls)
        gaps.append(float((got - reference).norm() / reference.norm()))
    assert 1.7 < gaps[0] / gaps[1] < 2.3, gaps


@pytest.mark.parametrize("mode", [None, "backsolve", "checkpoint"])
@pytest.mark.parametrize("name", ["rk4", "midpoint", "dopri5", "torchode:dopri5", "torchdiffeq:rk4"])
def test_gradcheck(name, mode):
    weight = torch.tensor([[-0.5, 1.0], [-1.0, -0.3]], dtype=F64, requires_grad=True)
    y0 = torch.tensor([0.7, -0.4], dtype=F64, requires_grad=True)
    controls = _controls(name)
    if not solvers.info(name).adaptive and solvers.info(name).backend == "node_rl":
        controls = dict(options={"steps": 200})

    def solution(y0, weight):
        field = lambda t, y: torch.tanh(y @ weight.T) + 0.1 * torch.sin(t)
        return node_rl.solve(field, y0, T01, name, adjoint=mode, adjoint_params=(weight,), **controls)

    assert torch.autograd.gradcheck(solution, (y0, weight), atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("mode", [None, "backsolve", "checkpoint"])
@pytest.mark.parametrize("name", ["rk4", "dopri5", "torchode:tsit5"])
def test_gradient_of_a_linear_system_is_the_analytic_one(name, mode):
    # L = w . y(1) with y(1) = expm(A) y0, so dL/dy0 = expm(A)^T w.
    a = np.array([[-0.4, 1.0], [-1.0, -0.2]])
    w = torch.tensor([1.0, -2.0], dtype=F64)
    matrix = torch.tensor(a, dtype=F64)
    y0 = torch.tensor([0.5, 1.5], dtype=F64, requires_grad=True)
    controls = dict(options={"steps": 200}) if name == "rk4" else dict(rtol=1e-10, atol=1e-12)
    ys = node_rl.solve(lambda t, y: y @ matrix.T, y0, torch.tensor([0.0, 1.0], dtype=F64), name, adjoint=mode,
                       adjoint_params=(), **controls)
    (grad,) = torch.autograd.grad((ys[-1] * w).sum(), (y0,))
    np.testing.assert_allclose(grad.numpy(), scipy.linalg.expm(a).T @ w.numpy(), rtol=1e-8)


@pytest.mark.parametrize("mode", [None, "backsolve", "checkpoint"])
def test_every_parameter_of_a_module_gets_a_gradient(mode):
    field = MLPField()
    ys = node_rl.solve(field, torch.ones(2, 3, dtype=F64), T01, "rk4", adjoint=mode, options={"steps": 4})
    ys[-1].sum().backward()
    for name, parameter in field.named_parameters():
        assert parameter.grad is not None and float(parameter.grad.abs().sum()) > 0, name


def _saved_bytes_during_forward(mode, steps):
    saved = []

    def pack(tensor):
        saved.append(tensor.numel() * tensor.element_size())
        return tensor

    field = MLPField()
    y0 = torch.ones(4, 3, dtype=F64, requires_grad=True)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        ys = node_rl.solve(field, y0, torch.tensor([0.0, 1.0], dtype=F64), "rk4", adjoint=mode,
                           options={"steps": steps})
    ys[-1].sum().backward()
    return sum(saved)


def test_backsolve_keeps_no_graph_of_the_steps():
    assert _saved_bytes_during_forward("backsolve", 1000) == _saved_bytes_during_forward("backsolve", 10)
    assert _saved_bytes_during_forward(None, 100) > 9 * _saved_bytes_during_forward(None, 10)
    # Checkpointing stores about sqrt(steps) states.
    assert _saved_bytes_during_forward("checkpoint", 400) < _saved_bytes_during_forward(None, 400) / 10


def test_unsupported_modes_and_missing_parameters_are_refused():
    y0 = torch.ones(2, dtype=F64, requires_grad=True)
    t = torch.tensor([0.0, 1.0], dtype=F64)
    with pytest.raises(ValueError, match=r"does not support adjoint='checkpoint'.*supports \[None, 'backsolve'\]"):
        node_rl.solve(lambda t, y: -y, y0, t, "torchdiffeq:scipy_solver", adjoint="checkpoint")
    with pytest.raises(ValueError, match="use adjoint='backsolve'"):
        node_rl.solve(lambda t, y: -y, y0, t, "torchdiffeq:scipy_solver")
    with pytest.raises(ValueError, match="adjoint_params"):
        node_rl.solve(lambda t, y: -y, y0, t, "rk4", adjoint="backsolve")
    with pytest.raises(ValueError, match="adjoint must be one of"):
        node_rl.solve(lambda t, y: -y, y0, t, "rk4", adjoint="adjoint")


def test_scipy_solver_gradients_through_backsolve():
    y0 = torch.tensor([1.0, 2.0], dtype=F64, requires_grad=True)
    ys = node_rl.solve(lambda t, y: -y, y0, torch.tensor([0.0, 1.0], dtype=F64), "torchdiffeq:scipy_solver",
                       rtol=1e-10, atol=1e-12, adjoint="backsolve", adjoint_params=())
    (grad,) = torch.autograd.grad(ys[-1].sum(), (y0,))
    torch.testing.assert_close(grad, torch.full((2,), np.exp(-1.0), dtype=F64), rtol=1e-7, atol=0)


def test_rollout_under_inference_mode_then_training_on_the_same_grid():
    # The time grid is cached; a first solve under inference_mode must not poison later training.
    weight = torch.randn(3, 3, dtype=F64, requires_grad=True)
    field = lambda t, y: torch.tanh(y @ weight) * t
    t = torch.tensor([0.0, 1.0], dtype=F64)
    with torch.inference_mode():
        node_rl.solve(field, torch.ones(2, 3, dtype=F64), t, "rk4", options={"steps": 7})
    node_rl.solve(field, torch.ones(2, 3, dtype=F64), t, "rk4", options={"steps": 7})[-1].sum().backward()
    assert weight.grad is not None and float(weight.grad.abs().sum()) > 0


def test_torchode_backsolve_gives_func_the_per_sample_time_shape():
    torch.manual_seed(0)
    linear = torch.nn.Linear(3, 2).double()
    field = lambda t, y: linear(torch.cat([y, t.expand(y.shape[0], 1)], dim=-1))
    y0 = torch.randn(4, 2, dtype=F64, requires_grad=True)
    grads = {}
    for mode in (None, "backsolve"):
        ys = node_rl.solve(field, y0, torch.tensor([0.0, 1.0], dtype=F64), "torchode:tsit5", rtol=1e-10, atol=1e-12,
                           adjoint=mode, adjoint_params=tuple(linear.parameters()))
        grads[mode] = torch.autograd.grad(ys[-1].sum(), (y0, linear.weight))
    for got, want in zip(grads["backsolve"], grads[None]):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-9)


def test_backsolve_of_a_field_that_ignores_the_state():
    y0 = torch.ones(3, dtype=F64, requires_grad=True)
    for name in ("rk4", "dopri5"):
        ys = node_rl.solve(lambda t, y: torch.ones_like(y) * t, y0, torch.tensor([0.0, 1.0], dtype=F64), name,
                           adjoint="backsolve", adjoint_params=())
        (grad,) = torch.autograd.grad(ys[-1].sum(), (y0,))
        torch.testing.assert_close(grad, torch.ones(3, dtype=F64))
        torch.testing.assert_close(ys[-1].detach(), torch.full((3,), 1.5, dtype=F64))


def test_a_bare_tensor_as_adjoint_params_is_refused():
    weight = torch.eye(2, dtype=F64, requires_grad=True)
    with pytest.raises(TypeError, match=r"wrap a single tensor as \(W,\)"):
        node_rl.solve(lambda t, y: y @ weight, torch.ones(2, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "rk4",
                      adjoint="backsolve", adjoint_params=weight)


def test_scipy_solver_refuses_a_plain_solve_of_a_closure_that_needs_a_gradient():
    weight = torch.eye(2, dtype=F64, requires_grad=True)
    with pytest.raises(ValueError, match="use adjoint='backsolve'"):
        node_rl.solve(lambda t, y: y @ weight, torch.ones(2, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                      "torchdiffeq:scipy_solver")
    with torch.no_grad():
        node_rl.solve(lambda t, y: y @ weight, torch.ones(2, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                      "torchdiffeq:scipy_solver")


def test_gradients_with_respect_to_t_where_supported_and_refused_elsewhere():
    y0 = torch.ones(2, dtype=F64)
    t = torch.tensor([0.0, 1.0], dtype=F64, requires_grad=True)
    ys = node_rl.solve(lambda t, y: -y, y0, t, "dopri5", rtol=1e-10, atol=1e-12)
    (grad,) = torch.autograd.grad(ys[-1].sum(), (t,))
    # d/dt1 of 2 exp(-(t1 - t0)) is -2 exp(-1); d/dt0 is +2 exp(-1).
    torch.testing.assert_close(grad, torch.tensor([2.0, -2.0], dtype=F64) * np.exp(-1.0), rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="t requires grad, but rk4 gives gradients with respect to t in no"):
        node_rl.solve(lambda t, y: -y, y0, t, "rk4")
    with pytest.raises(ValueError, match=r"only with adjoint in \[None, 'backsolve'\]"):
        node_rl.solve(lambda t, y: -y, y0, t, "dopri5", adjoint="checkpoint")
    node_rl.solve(lambda t, y: -y, y0, t.detach(), "rk4")
