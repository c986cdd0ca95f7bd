"""The adaptive ESDIRK methods (kvaerno5, kvaerno3): the reference problems, gradients and failures
that radau5 is held to in test_stiff.py."""

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

import node_rl
from node_rl import solvers
from node_rl.solvers import SolverError
from node_rl.solvers.implicit.esdirk_tableaux import KVAERNO3, KVAERNO5
# The stiff linear test system and its expm gradient, as radau5 is checked on them.
from test_stiff import LOSS_W, STIFF_A, STIFF_Y0, _expm_gradient
from stiff_problems import (HIRES_AT_END, HIRES_END, HIRES_Y0, OREGO_AT_END, OREGO_END, OREGO_Y0, ROBERTSON_Y0,
                            VAN_DER_POL_1000_AT_2000, VAN_DER_POL_Y0, hires, orego, orego_numpy, robertson,
                            robertson_numpy, van_der_pol, van_der_pol_numpy)

F64 = torch.float64
ESDIRK = ["kvaerno5", "kvaerno3"]
# kvaerno5's accepted steps against scipy Radau's at the same tolerances (the issue's target; stiff_bench prints it).
STEP_RATIO_TARGET = 1.5


def _relative_error(got, want):
    return float(np.max(np.abs(np.asarray(got) / np.asarray(want) - 1)))


def _solve(field, y0, end, method, **controls):
    return node_rl.solve(field, torch.tensor(y0, dtype=F64), torch.tensor([0.0, end], dtype=F64), method,
                         return_stats=True, **controls)


@pytest.mark.parametrize("name,tableau", [("kvaerno5", KVAERNO5), ("kvaerno3", KVAERNO3)])
def test_registered_with_what_they_are(name, tableau):
    info = solvers.info(name)
    assert (info.order, info.adaptive, info.implicit, info.per_sample, info.l_stable) == (tableau.order, True, True,
                                                                                          True, True)
    assert set(info.adjoint_modes) == {None, "backsolve", "checkpoint"}
    assert info.budget[0] == "max_steps" and {"jac", "first_step", "max_step"} <= set(info.options)
    assert name in solvers.available()


@pytest.mark.parametrize("tableau", [KVAERNO5, KVAERNO3])
def test_the_tableaux_are_stiffly_accurate_and_l_stable(tableau):
    a, b = np.array(tableau.a), np.array(tableau.b)
    assert np.array_equal(b, a[-1]) and np.allclose(a.sum(axis=1), tableau.c, atol=1e-15)
    assert np.all(np.diag(a)[1:] == tableau.gamma) and np.all(a[0] == 0) and np.allclose(np.triu(a, 1), 0)
    ones = np.ones(len(b))
    stability = lambda z: 1 + z * b @ np.linalg.solve(np.eye(len(b)) - z * a, ones)
    assert abs(stability(-1e8)) < 1e-6  # L-stable: R(-inf) = 0
    assert max(abs(stability(1j * y)) for y in np.logspace(-3, 3, 200)) <= 1 + 1e-12  # A-stable on the axis


@pytest.mark.parametrize("method", ESDIRK)
@pytest.mark.parametrize("end", [100.0, 1e5])
def test_robertson_against_scipy_radau_at_tight_tolerance(method, end):
    reference = scipy.integrate.solve_ivp(robertson_numpy, (0.0, end), ROBERTSON_Y0, method="Radau",
                                          rtol=1e-10, atol=1e-14).y[:, -1]
    ys, stats = _solve(robertson, ROBERTSON_Y0, end, method, rtol=1e-7, atol=1e-12)
    assert _relative_error(ys[-1].numpy(), reference) <= 1e-4
    assert int(stats.steps) < 3000


@pytest.mark.parametrize("method", ESDIRK)
def test_van_der_pol_mu_1000_against_the_published_value(method):
    ys, stats = _solve(van_der_pol(1000.0), VAN_DER_POL_Y0, 2000.0, method, rtol=1e-6, atol=1e-8)
    assert _relative_error(ys[-1].numpy(), VAN_DER_POL_1000_AT_2000) <= 1e-4


@pytest.mark.parametrize("method", ESDIRK)
def test_hires_against_the_published_reference(method):
    ys, _ = _solve(hires, HIRES_Y0, HIRES_END, method, rtol=1e-7, atol=1e-11)
    assert _relative_error(ys[-1].numpy(), HIRES_AT_END) <= 1e-4


@pytest.mark.parametrize("method,rtol", [("kvaerno5", 1e-7), ("kvaerno3", 1e-6)])
def test_orego_against_the_published_reference(method, rtol):
    ys, _ = _solve(orego, OREGO_Y0, OREGO_END, method, rtol=rtol, atol=1e-9)
    assert _relative_error(ys[-1].numpy(), OREGO_AT_END) <= 1e-4


@pytest.mark.parametrize("name,field,field_np,y0,end,atol", [
    ("Robertson", robertson, robertson_numpy, ROBERTSON_Y0, 1e5, 1e-10),
    ("Van der Pol", van_der_pol(1000.0), van_der_pol_numpy(1000.0), VAN_DER_POL_Y0, 2000.0, 1e-6),
    ("OREGO", orego, orego_numpy, OREGO_Y0, OREGO_END, 1e-6),
])
def test_kvaerno5_takes_at_most_one_and_a_half_times_scipy_radaus_steps_at_1e3_accuracy(name, field, field_np, y0,
                                                                                         end, atol):
    reference = scipy.integrate.solve_ivp(field_np, (0.0, end), y0, method="Radau", rtol=1e-11,
                                          atol=atol * 1e-4).y[:, -1]
    theirs = scipy.integrate.solve_ivp(field_np, (0.0, end), y0, method="Radau", rtol=1e-6, atol=atol)
    ys, stats = _solve(field, y0, end, "kvaerno5", rtol=1e-6, atol=atol)
    assert _relative_error(ys[-1].numpy(), reference) <= 1e-3
    assert int(stats.steps) <= STEP_RATIO_TARGET * (len(theirs.t) - 1)


@pytest.mark.parametrize("method,rtol", [("kvaerno5", 1e-6), ("kvaerno3", 1e-4)])
def test_a_batch_of_rows_steps_independently_and_equals_solo_solves(method, rtol):
    mu = torch.tensor([5.0, 50.0, 500.0], dtype=F64)
    y0 = torch.tensor([VAN_DER_POL_Y0] * 3, dtype=F64)
    t = torch.tensor([0.0, 20.0, 50.0], dtype=F64)
    ys, stats = node_rl.solve(van_der_pol(mu), y0, t, method, rtol=rtol, atol=rtol * 1e-2, return_stats=True)
    assert ys.shape == (3, 3, 2) and stats.steps.shape == (3,)
    for row in range(3):
        solo, solo_stats = node_rl.solve(van_der_pol(float(mu[row])), y0[row], t, method, rtol=rtol,
                                         atol=rtol * 1e-2, return_stats=True)
        torch.testing.assert_close(ys[:, row], solo, rtol=1e-9, atol=1e-12)
        assert int(stats.steps[row]) == int(solo_stats.steps)
    assert len(set(stats.steps.tolist())) == 3


@pytest.mark.parametrize("method", ESDIRK)
def test_steps_land_on_a_dense_output_grid(method):
    t = torch.linspace(0.0, 1e5, 60, dtype=F64)
    ys = node_rl.solve(robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), t, method, rtol=1e-6, atol=1e-10)
    reference = scipy.integrate.solve_ivp(robertson_numpy, (0.0, 1e5), ROBERTSON_Y0, method="Radau", rtol=1e-10,
                                          atol=1e-14, t_eval=t.numpy()).y.T
    assert np.max(np.abs(ys.numpy() - reference) / (np.abs(reference) + 1e-10)) < 1e-3


@pytest.mark.parametrize("method,order", [("kvaerno5", 5), ("kvaerno3", 3)])
def test_the_error_falls_with_the_tolerance_as_the_order_says(method, order):
    # y' = -y + sin(t) (not stiff, exact solution known): error against rtol over two decades.
    exact = lambda t: 1.5 * math.exp(-t) + 0.5 * (math.sin(t) - math.cos(t))
    errors, steps = [], []
    for rtol in (1e-4, 1e-6):
        ys, stats = _solve(lambda t, y: -y + torch.sin(t), (1.0,), 5.0, method, rtol=rtol, atol=rtol * 1e-3)
        errors.append(abs(float(ys[-1, 0]) - exact(5.0)))
        steps.append(int(stats.steps))
    assert errors[1] < errors[0] / 20
    # Steps grow like tol^(-1/order): a hundredfold tighter tolerance costs 100^(1/order) times the steps.
    assert steps[1] / steps[0] == pytest.approx(100 ** (1 / order), rel=0.35)


# -- gradients (as test_stiff.py's for radau5) ---------------------------------------------------

# Third order needs (rtol)^(-1/3) steps: kvaerno3 is checked at looser tolerances to keep these quick. The
# gradchecks run in fast mode (along random directions: 2 solves where the full check needs 12), except
# kvaerno5's without an adjoint, which checks every entry.
GRADCHECK_CONTROLS = {"kvaerno5": dict(rtol=1e-8, atol=1e-11), "kvaerno3": dict(rtol=1e-6, atol=1e-9)}
ACCURATE_CONTROLS = {"kvaerno5": dict(rtol=1e-10, atol=1e-12), "kvaerno3": dict(rtol=1e-7, atol=1e-10)}
@pytest.mark.parametrize("method,mode", [(m, mode) for m in ESDIRK for mode in (None, "backsolve", "checkpoint")])
def test_gradcheck_on_a_stiff_linear_system(method, mode):
    def solution(y0, matrix):
        field = lambda t, y: y @ matrix.T + 0.1 * torch.sin(t)
        return node_rl.solve(field, y0, torch.tensor([0.0, 0.5], dtype=F64), method, adjoint=mode,
                             adjoint_params=(matrix,), **GRADCHECK_CONTROLS[method])

    inputs = (torch.tensor(STIFF_Y0, dtype=F64, requires_grad=True),
              torch.tensor(STIFF_A, dtype=F64, requires_grad=True))
    full = method == "kvaerno5" and mode is None
    assert torch.autograd.gradcheck(solution, inputs, atol=1e-6, rtol=1e-4, fast_mode=not full)


@pytest.mark.parametrize("method,mode", [(m, mode) for m in ESDIRK for mode in (None, "backsolve", "checkpoint")])
def test_gradient_with_respect_to_the_matrix_is_the_derivative_of_expm(method, mode):
    matrix = torch.tensor(STIFF_A, dtype=F64, requires_grad=True)
    y0 = torch.tensor(STIFF_Y0, dtype=F64, requires_grad=True)
    ys = node_rl.solve(lambda t, y: y @ matrix.T, y0, torch.tensor([0.0, 1.0], dtype=F64), method, adjoint=mode,
                       adjoint_params=(matrix,), **ACCURATE_CONTROLS[method])
    grad_a, grad_y0 = torch.autograd.grad((ys[-1] * torch.tensor(LOSS_W, dtype=F64)).sum(), (matrix, y0))
    want_a, want_y0 = _expm_gradient()
    assert np.abs(grad_a.numpy() - want_a).max() / np.abs(want_a).max() <= 1e-5
    assert np.abs(grad_y0.numpy() - want_y0).max() / np.abs(want_y0).max() <= 1e-5


@pytest.mark.parametrize("method", ["kvaerno5"])  # kvaerno3's gradients: the gradchecks and expm tests above
def test_a_nonlinear_batched_gradient_matches_radau5s(method):
    # Two independent implicit methods, both by the implicit function theorem, at tight tolerances.
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 4)).double()
    y0 = torch.randn(3, 4, dtype=F64)
    grads = {}
    for name, controls in ((method, ACCURATE_CONTROLS[method]), ("radau5", dict(rtol=1e-10, atol=1e-12))):
        ys = node_rl.solve(lambda t, y: net(y) - 100.0 * y, y0, torch.tensor([0.0, 0.5], dtype=F64), name,
                           **controls)
        grads[name] = torch.autograd.grad(ys[-1].square().sum(), list(net.parameters()))
    for ours, theirs in zip(grads[method], grads["radau5"]):
        torch.testing.assert_close(ours, theirs, rtol=1e-4 if method == "kvaerno3" else 1e-5, atol=1e-9)


# -- failures --------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", ESDIRK)
def test_newton_failing_down_to_the_minimum_step_is_a_solver_error(method):
    field = lambda t, y: torch.where(t > 0.3, torch.full_like(y, float("nan")), -y)
    with pytest.raises(SolverError) as caught:
        node_rl.solve(field, torch.ones(2, 1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), method)
    error = caught.value
    assert error.method == method and 0.29 < error.t <= 0.3
    assert "step size underflow" in error.cause and "non-finite" in error.cause and "batch row 0" in error.cause


@pytest.mark.parametrize("method", ESDIRK)
def test_step_budget(method):
    with pytest.raises(SolverError, match=r"step budget exhausted: 10 attempted steps; raise options\['max_steps'\]"):
        node_rl.solve(robertson, torch.tensor(ROBERTSON_Y0, dtype=F64), torch.tensor([0.0, 1e5], dtype=F64), method,
                      options={"max_steps": 10})


@pytest.mark.parametrize("method", ESDIRK)
def test_a_field_not_finite_at_the_start_is_refused(method):
    with pytest.raises(SolverError, match="nan or inf at the initial state"):
        node_rl.solve(lambda t, y: -y / t, torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), method)


def test_a_latent_ode_block_trains_through_kvaerno5():
    # The block with the ESDIRK method: forward, backward, and the per-row statistics it keeps.
    torch.manual_seed(0)
    block = node_rl.LatentODEBlock(5, 3, latent_dim=6, hidden=8, method="kvaerno5")
    x = torch.randn(4, 5)
    block(x).square().mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in block.parameters())
    stats = block.last_stats
    assert stats.steps.shape == (4,) and stats.jacobian_path == "torch.func" and block.nfe > 0
