"""Implicit methods on stiff reference problems, their gradients, and their failures."""

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

import node_rl
from node_rl import solvers
from node_rl.solvers import SolverError
from stiff_problems import (HIRES_AT_END, HIRES_END, HIRES_Y0, ROBERTSON_Y0, VAN_DER_POL_1000_AT_2000, VAN_DER_POL_Y0,
                            hires, robertson, robertson_numpy, van_der_pol)

F64 = torch.float64
IMPLICIT = ["backward_euler", "implicit_midpoint", "radau5", "scipy:BDF", "scipy:Radau", "scipy:LSODA"]
ADAPTIVE_IMPLICIT = ["radau5", "scipy:BDF", "scipy:Radau", "scipy:LSODA"]


def _relative_error(got, want):
    return float(np.max(np.abs(np.asarray(got) / np.asarray(want) - 1)))


def test_the_implicit_methods_are_registered_as_implicit():
    for name in IMPLICIT:
        assert solvers.info(name).implicit, name
    assert solvers.info("radau5").adaptive and solvers.info("radau5").per_sample
    assert not solvers.info("backward_euler").adaptive and solvers.info("backward_euler").order == 1
    assert solvers.info("implicit_midpoint").order == 2


@pytest.mark.parametrize("method", ADAPTIVE_IMPLICIT)
@pytest.mark.parametrize("end", [100.0, 1e5])
def test_robertson_against_scipy_radau_at_tight_tolerance(method, end):
    reference = scipy.integrate.solve_ivp(robertson_numpy, (0.0, end), ROBERTSON_Y0, method="Radau",
                                          rtol=1e-10, atol=1e-14).y[:, -1]
    ys, stats = node_rl.solve(robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), torch.tensor([0.0, end], dtype=F64),
                              method, rtol=1e-7, atol=1e-12, return_stats=True)
    assert _relative_error(ys[-1].numpy(), reference) <= 1e-4
    # An explicit method needs millions of steps here (its step is bounded by 1/3e7-scale rates).
    assert int(stats.steps) < 2000


def test_van_der_pol_mu_1000_against_the_published_value():
    ys, stats = node_rl.solve(van_der_pol(1000.0), torch.tensor(VAN_DER_POL_Y0, dtype=F64),
                              torch.tensor([0.0, 2000.0], dtype=F64), "radau5", rtol=1e-6, atol=1e-8,
                              return_stats=True)
    assert _relative_error(ys[-1].numpy(), VAN_DER_POL_1000_AT_2000) <= 1e-4
    assert int(stats.steps) < 2000


def test_an_explicit_method_cannot_do_what_radau5_does():
    # The same problem with dopri5 runs out of a budget of 5000 steps (radau5 needs about 600):
    # stiffness is real here.
    with pytest.raises(SolverError, match="step budget exhausted"):
        node_rl.solve(van_der_pol(1000.0), torch.tensor(VAN_DER_POL_Y0, dtype=F64),
                      torch.tensor([0.0, 2000.0], dtype=F64), "dopri5", rtol=1e-6, atol=1e-8,
                      options={"max_num_steps": 5000})


def test_hires_against_the_published_reference():
    ys, stats = node_rl.solve(hires, torch.tensor(HIRES_Y0, dtype=F64), torch.tensor([0.0, HIRES_END], dtype=F64),
                              "radau5", rtol=1e-7, atol=1e-11, return_stats=True)
    assert _relative_error(ys[-1].numpy(), HIRES_AT_END) <= 1e-4
    assert int(stats.steps) < 2000


# How far radau5's accepted steps may be from scipy Radau's (docs/solvers.md states it).
SCIPY_RADAU_STEP_TOLERANCE = 0.1


def test_radau5_matches_scipy_radau_step_for_step():
    ours = node_rl.solve(robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), torch.tensor([0.0, 100.0], dtype=F64),
                         "radau5", rtol=1e-6, atol=1e-10, return_stats=True)[1]
    theirs = scipy.integrate.solve_ivp(robertson_numpy, (0.0, 100.0), ROBERTSON_Y0, method="Radau", rtol=1e-6,
                                       atol=1e-10)
    assert abs(int(ours.steps) - (len(theirs.t) - 1)) <= SCIPY_RADAU_STEP_TOLERANCE * (len(theirs.t) - 1)


def test_a_batch_of_rows_steps_independently_and_equals_solo_solves():
    mu = torch.tensor([5.0, 50.0, 500.0], dtype=F64)
    y0 = torch.tensor([VAN_DER_POL_Y0] * 3, dtype=F64)
    t = torch.tensor([0.0, 20.0, 50.0], dtype=F64)
    ys, stats = node_rl.solve(van_der_pol(mu), y0, t, "radau5", rtol=1e-6, atol=1e-8, return_stats=True)
    assert ys.shape == (3, 3, 2) and stats.steps.shape == (3,)
    for row in range(3):
        solo, solo_stats = node_rl.solve(van_der_pol(float(mu[row])), y0[row], t, "radau5", rtol=1e-6, atol=1e-8,
                                         return_stats=True)
        torch.testing.assert_close(ys[:, row], solo, rtol=1e-9, atol=1e-12)
        assert int(stats.steps[row]) == int(solo_stats.steps)
    assert len(set(stats.steps.tolist())) == 3


@pytest.mark.parametrize("method,order,steps", [("backward_euler", 1, 40), ("implicit_midpoint", 2, 40)])
def test_fixed_step_implicit_convergence_order_on_a_stiff_system(method, order, steps):
    a = np.array([[-1.0, 1.0], [0.0, -50.0]])
    y0 = np.array([1.0, 1.0])
    exact = scipy.linalg.expm(a) @ y0
    matrix = torch.tensor(a, dtype=F64)

    def error(n):
        ys = node_rl.solve(lambda t, y: y @ matrix.T, torch.tensor(y0, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                           method, options={"steps": n})
        return float(np.abs(ys[-1].numpy() - exact).max())

    measured = math.log2(error(steps) / error(2 * steps))
    assert abs(measured - order) <= 0.3, measured


def test_backward_euler_is_stable_where_explicit_euler_explodes():
    matrix = torch.tensor([[-1000.0]], dtype=F64)
    t = torch.tensor([0.0, 1.0], dtype=F64)
    stable = node_rl.solve(lambda t, y: y @ matrix.T, torch.ones(1, dtype=F64), t, "backward_euler",
                           options={"steps": 10})
    assert 0 < float(stable[-1]) < 1e-20
    with pytest.raises(SolverError, match="non-finite"):
        node_rl.solve(lambda t, y: y @ matrix.T, torch.ones(1, dtype=F64), torch.tensor([0.0, 100.0], dtype=F64),
                      "euler", options={"steps": 1000})


def test_a_user_jacobian_gives_the_same_solution():
    def jac(t, y):
        y1, y2, y3 = y
        return torch.tensor([[-0.04, 1e4 * y3, 1e4 * y2], [0.04, -1e4 * y3 - 6e7 * y2, -1e4 * y2],
                             [0.0, 6e7 * y2, 0.0]], dtype=y.dtype)

    args = (robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), torch.tensor([0.0, 10.0], dtype=F64))
    with_jac = node_rl.solve(*args, "radau5", rtol=1e-7, atol=1e-12, options={"jac": jac})
    autograd = node_rl.solve(*args, "radau5", rtol=1e-7, atol=1e-12)
    torch.testing.assert_close(with_jac, autograd, rtol=1e-10, atol=1e-14)
    with pytest.raises(ValueError, match=r"options\['jac'\] returned shape \(2, 2\), expected \(3, 3\)"):
        node_rl.solve(*args, "radau5", options={"jac": lambda t, y: torch.eye(2, dtype=F64)})


# -- gradients -------------------------------------------------------------------------------

STIFF_A = np.array([[-1.0, 2.0], [0.0, -200.0]])
STIFF_Y0 = np.array([1.0, 0.5])
LOSS_W = np.array([1.0, -2.0])


def _controls(method):
    if method in ("backward_euler", "implicit_midpoint"):
        return dict(options={"steps": 20})
    return dict(rtol=1e-8, atol=1e-11)


def _modes(method):
    return [mode for mode in (None, "backsolve", "checkpoint") if mode in solvers.info(method).adjoint_modes
            and not (method.startswith("scipy:") and mode is None)]


@pytest.mark.parametrize("method,mode", [(m, mode) for m in IMPLICIT for mode in _modes(m)])
def test_gradcheck_on_a_stiff_linear_system(method, mode):
    def solution(y0, matrix):
        field = lambda t, y: y @ matrix.T + 0.1 * torch.sin(t)
        return node_rl.solve(field, y0, torch.tensor([0.0, 0.5], dtype=F64), method, adjoint=mode,
                             adjoint_params=(matrix,), **_controls(method))

    inputs = (torch.tensor(STIFF_Y0, dtype=F64, requires_grad=True),
              torch.tensor(STIFF_A, dtype=F64, requires_grad=True))
    assert torch.autograd.gradcheck(solution, inputs, atol=1e-6, rtol=1e-4)


def _expm_gradient():
    """d/dA and d/dy0 of w . expm(A) y0, from scipy's Frechet derivative."""
    grad_a = np.zeros_like(STIFF_A)
    for i in range(2):
        for j in range(2):
            direction = np.zeros_like(STIFF_A)
            direction[i, j] = 1.0
            grad_a[i, j] = LOSS_W @ scipy.linalg.expm_frechet(STIFF_A, direction, compute_expm=False) @ STIFF_Y0
    return grad_a, scipy.linalg.expm(STIFF_A).T @ LOSS_W


@pytest.mark.parametrize("method,mode,controls", [
    *[("radau5", mode, dict(rtol=1e-10, atol=1e-12)) for mode in (None, "backsolve", "checkpoint")],
    *[("implicit_midpoint", mode, dict(options={"steps": 2000})) for mode in (None, "backsolve")],
    *[(name, "backsolve", dict(rtol=1e-10, atol=1e-12)) for name in ("scipy:Radau", "scipy:BDF", "scipy:LSODA")],
])
def test_gradient_with_respect_to_the_matrix_is_the_derivative_of_expm(method, mode, controls):
    matrix = torch.tensor(STIFF_A, dtype=F64, requires_grad=True)
    y0 = torch.tensor(STIFF_Y0, dtype=F64, requires_grad=True)
    ys = node_rl.solve(lambda t, y: y @ matrix.T, y0, torch.tensor([0.0, 1.0], dtype=F64), method, adjoint=mode,
                       adjoint_params=(matrix,), **controls)
    grad_a, grad_y0 = torch.autograd.grad((ys[-1] * torch.tensor(LOSS_W, dtype=F64)).sum(), (matrix, y0))
    want_a, want_y0 = _expm_gradient()
    assert np.abs(grad_a.numpy() - want_a).max() / np.abs(want_a).max() <= 1e-5
    assert np.abs(grad_y0.numpy() - want_y0).max() / np.abs(want_y0).max() <= 1e-5


def test_backward_euler_gradient_converges_to_the_expm_derivative_at_first_order():
    want_a, _ = _expm_gradient()
    errors = []
    for steps in (200, 400):
        matrix = torch.tensor(STIFF_A, dtype=F64, requires_grad=True)
        ys = node_rl.solve(lambda t, y, matrix=matrix: y @ matrix.T, torch.tensor(STIFF_Y0, dtype=F64),
                           torch.tensor([0.0, 1.0], dtype=F64), "backward_euler", options={"steps": steps})
        (grad_a,) = torch.autograd.grad((ys[-1] * torch.tensor(LOSS_W, dtype=F64)).sum(), (matrix,))
        errors.append(np.abs(grad_a.numpy() - want_a).max())
    assert 1.7 < errors[0] / errors[1] < 2.3, errors


def _count_nodes(output, name):
    seen, stack, count = set(), [output.grad_fn], 0
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        count += type(node).__name__ == name
        stack.extend(next_node for next_node, _ in node.next_functions)
    return count


def test_radau5_gradient_graph_holds_one_residual_per_step_and_no_newton_iteration():
    # Gradients come from the implicit function theorem: the graph from the output back to
    # y0 holds exactly one residual (three stage evaluations) per accepted step.
    matrix = torch.tensor(STIFF_A, dtype=F64, requires_grad=True)
    y0 = torch.tensor(STIFF_Y0, dtype=F64, requires_grad=True)
    ys, stats = node_rl.solve(lambda t, y: torch.tanh(y) @ matrix.T, y0, torch.tensor([0.0, 1.0], dtype=F64),
                              "radau5", rtol=1e-6, atol=1e-9, return_stats=True)
    assert _count_nodes(ys[-1], "TanhBackward0") == 3 * int(stats.steps)
    assert int(stats.nfe) > 6 * int(stats.steps)  # while Newton took more evaluations than that
    ys[-1].sum().backward()
    assert matrix.grad is not None and y0.grad is not None


def test_scipy_methods_need_backsolve_for_gradients():
    y0 = torch.ones(2, dtype=F64, requires_grad=True)
    with pytest.raises(ValueError, match="use adjoint='backsolve'"):
        node_rl.solve(lambda t, y: -y, y0, torch.tensor([0.0, 1.0], dtype=F64), "scipy:BDF")
    with pytest.raises(ValueError, match="does not support adjoint='checkpoint'"):
        node_rl.solve(lambda t, y: -y, y0, torch.tensor([0.0, 1.0], dtype=F64), "scipy:Radau", adjoint="checkpoint")


# -- failures --------------------------------------------------------------------------------

def test_singular_iteration_matrix_is_a_solver_error():
    # y' = y with h = 1: I - h J = 0.
    with pytest.raises(SolverError, match="backward_euler: solve stopped at t=0: .*singular"):
        node_rl.solve(lambda t, y: y, torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "backward_euler")


def test_non_finite_stages_at_a_fixed_step_are_a_solver_error():
    field = lambda t, y: torch.where(t > 0.5, torch.full_like(y, float("nan")), -y)
    with pytest.raises(SolverError, match=r"implicit_midpoint: solve stopped at t=0\.5.*non-finite"):
        node_rl.solve(field, torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "implicit_midpoint",
                      options={"steps": 4})


def test_radau5_newton_failing_down_to_the_minimum_step_is_a_solver_error():
    field = lambda t, y: torch.where(t > 0.3, torch.full_like(y, float("nan")), -y)
    with pytest.raises(SolverError) as caught:
        node_rl.solve(field, torch.ones(2, 1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "radau5")
    error = caught.value
    assert error.method == "radau5" and 0.29 < error.t <= 0.3
    assert "step size underflow" in error.cause and "non-finite" in error.cause and "batch row 0" in error.cause


def test_radau5_step_budget():
    with pytest.raises(SolverError, match="step budget exhausted"):
        node_rl.solve(robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), torch.tensor([0.0, 1e5], dtype=F64), "radau5",
                      options={"max_steps": 10})


def test_scipy_failure_is_a_solver_error():
    with pytest.raises(SolverError, match="scipy:BDF: solve stopped at t="):
        node_rl.solve(lambda t, y: y * y, torch.ones(1, dtype=F64), torch.tensor([0.0, 2.0], dtype=F64), "scipy:BDF")


# -- regressions found in review -------------------------------------------------------------

def test_radau5_on_a_dense_linspace_output_grid():
    # Steps that would end a few ulps short of an output are stretched onto it.
    t = torch.linspace(0.0, 1e5, 100, dtype=F64)
    ys = node_rl.solve(robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), t, "radau5", rtol=1e-6, atol=1e-10)
    reference = scipy.integrate.solve_ivp(robertson_numpy, (0.0, 1e5), ROBERTSON_Y0, method="Radau", rtol=1e-10,
                                          atol=1e-14, t_eval=t.numpy()).y.T
    assert np.max(np.abs(ys.numpy() - reference) / (np.abs(reference) + 1e-10)) < 1e-3


@pytest.mark.parametrize("method", ["scipy:Radau", "scipy:BDF", "radau5", "backward_euler"])
def test_parameter_gradient_with_decreasing_time(method):
    # y' = theta y from t=1 back to t=0: y(0) = y(1) exp(-theta), d/dtheta = -y(1) exp(-theta).
    theta = torch.tensor(0.7, dtype=F64, requires_grad=True)
    controls = dict(options={"steps": 2000}) if method == "backward_euler" else dict(rtol=1e-10, atol=1e-12)
    ys = node_rl.solve(lambda t, y: theta * y, torch.ones(1, dtype=F64), torch.tensor([1.0, 0.0], dtype=F64),
                       method, adjoint="backsolve", adjoint_params=(theta,), **controls)
    (grad,) = torch.autograd.grad(ys[-1].sum(), (theta,))
    assert float(grad) == pytest.approx(-math.exp(-0.7), rel=1e-3 if method == "backward_euler" else 1e-7)


def test_float32_fixed_step_newton_accepts_corrections_at_the_rounding_floor():
    field = van_der_pol(20.0)
    ys = node_rl.solve(field, torch.tensor([2.0, -0.3]), torch.tensor([0.0, 1.0]), "backward_euler",
                       rtol=1e-3, atol=1e-6, options={"steps": 400})
    reference = node_rl.solve(field, torch.tensor([2.0, -0.3], dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                              "backward_euler", options={"steps": 400})
    torch.testing.assert_close(ys[-1].double(), reference[-1], rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("method", ["backward_euler", "implicit_midpoint"])
def test_fixed_step_falls_back_to_full_newton(method):
    # y' = -k sin(y) with h k = 2: simplified Newton from the tangent guess fails here.
    ys = node_rl.solve(lambda t, y: -20.0 * torch.sin(y), torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                       method, options={"steps": 10})
    assert torch.isfinite(ys).all() and abs(float(ys[-1])) < 1e-2


def test_radau5_refuses_a_field_that_is_not_finite_at_the_start():
    with pytest.raises(SolverError, match="nan or inf at the initial state"):
        node_rl.solve(lambda t, y: -y / t, torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "radau5")


def test_radau5_with_atol_zero_and_a_zero_component():
    ys = node_rl.solve(lambda t, y: -y, torch.tensor([1.0, 0.0], dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                       "radau5", rtol=1e-8, atol=0.0)
    torch.testing.assert_close(ys[-1], torch.tensor([math.exp(-1.0), 0.0], dtype=F64), rtol=1e-6, atol=0)


def test_radau5_rtol_zero_keeps_a_newton_tolerance():
    field = van_der_pol(10.0)
    t = torch.tensor([0.0, 5.0], dtype=F64)
    reference = node_rl.solve(field, torch.tensor(VAN_DER_POL_Y0, dtype=F64), t, "radau5", rtol=1e-12, atol=1e-14)
    ys = node_rl.solve(field, torch.tensor(VAN_DER_POL_Y0, dtype=F64), t, "radau5", rtol=0.0, atol=1e-8)
    assert float((ys[-1] - reference[-1]).abs().max()) < 1e-6


def test_scipy_failures_and_budget_are_solver_errors():
    nan_late = lambda t, y: torch.where(t > 0.3, torch.full_like(y, float("nan")), -y)
    with pytest.raises(SolverError, match="scipy:LSODA"):
        node_rl.solve(nan_late, torch.ones(2, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "scipy:LSODA")
    with pytest.raises(SolverError, match=r"evaluation budget exhausted \(50 evaluations"):
        node_rl.solve(robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), torch.tensor([0.0, 1e5], dtype=F64),
                      "scipy:LSODA", options={"max_nfe": 50})
    with pytest.raises(SolverError, match="scipy Radau failed: .*singular"):
        node_rl.solve(lambda t, y: torch.sqrt(y), torch.tensor([0.0, 1.0], dtype=F64),
                      torch.tensor([0.0, 1.0], dtype=F64), "scipy:Radau")


def test_scipy_backsolve_with_a_first_step_longer_than_an_output_interval():
    theta = torch.tensor(0.7, dtype=F64, requires_grad=True)
    ys = node_rl.solve(lambda t, y: -theta * y, torch.ones(2, dtype=F64), torch.tensor([0.0, 0.1, 1.0], dtype=F64),
                       "scipy:Radau", adjoint="backsolve", adjoint_params=(theta,), options={"first_step": 0.5})
    (grad,) = torch.autograd.grad(ys[-1].sum(), (theta,))
    assert float(grad) == pytest.approx(-2 * math.exp(-0.7), rel=1e-5)


def test_implicit_checkpointing_keeps_the_step_budget():
    with pytest.raises(SolverError, match="needs 20 steps but max_steps=15"):
        node_rl.solve(lambda t, y: -y, torch.ones(1, dtype=F64, requires_grad=True),
                      torch.tensor([0.0, 1.0], dtype=F64), "backward_euler", adjoint="checkpoint",
                      options={"steps": 20, "max_steps": 15})


def test_radau5_graph_keeps_no_newton_matrices():
    # Per step the graph holds the residual's activations, not the (B, 3D, 3D) factorisation.
    saved = []
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Tanh(), torch.nn.Linear(16, 8)).double()
    field = lambda t, y: net(y) - 50.0 * y
    y0 = torch.randn(4, 8, dtype=F64, requires_grad=True)
    with torch.autograd.graph.saved_tensors_hooks(lambda x: saved.append(x.numel()) or x, lambda x: x):
        ys, stats = node_rl.solve(field, y0, torch.tensor([0.0, 1.0], dtype=F64), "radau5", rtol=1e-5, atol=1e-7,
                                  return_stats=True)
    newton_matrix = 4 * (3 * 8) ** 2
    assert sum(saved) / int(stats.steps.max()) < newton_matrix
    ys[-1].sum().backward()
    assert y0.grad is not None and all(p.grad is not None for p in net.parameters())
