"""Every registered explicit method against analytic solutions, and the fixed-step convergence orders."""

import math

import numpy as np
import pytest
import torch

import node_rl
from node_rl import solvers
from problems import PROBLEMS, exact_path

# torchdiffeq 0.2.5's explicit Adams-Bashforth gets worse as the step shrinks (upstream bug, see
# test_torchdiffeq_explicit_adams_is_still_broken); torchdiffeq:scipy_solver is not an explicit method.
KNOWN_BROKEN = {"torchdiffeq:explicit_adams"}
EXPLICIT = [name for name in solvers.available()
            if not solvers.info(name).implicit and name not in KNOWN_BROKEN | {"torchdiffeq:scipy_solver"}]
# Step per order, a power of two so that the grid lands on the outputs (torchdiffeq's
# fixed-grid solvers interpolate linearly at outputs off their grid).
STEP_FOR_ORDER = {1: 2.0 ** -10, 2: 2.0 ** -7, 3: 2.0 ** -6, 4: 2.0 ** -5}


def _controls(name, dtype):
    record = solvers.info(name)
    if record.adaptive:
        # torchdiffeq interpolates at outputs (dopri8's interpolant is only 4th order),
        # so the bounds are on the global error at the outputs, not on rtol.
        if dtype == torch.float32:
            return dict(rtol=1e-7, atol=1e-8), 5e-4
        # Low orders pay many steps for tight tolerances; their global error is checked looser. At rtol 1e-8
        # the second-order pairs take 23,000 steps on linear_expm (adaptive_heun, 15 s a solve); at 1e-7,
        # 7,000, with errors up to 2.4e-5 (fehlberg2) and 8.1e-7 (adaptive_heun).
        if record.order and record.order <= 2:
            return dict(rtol=1e-7, atol=1e-9), 1e-4
        if record.order == 3:
            return dict(rtol=1e-8, atol=1e-10), 5e-5
        return dict(rtol=1e-9, atol=1e-11), 1e-5
    h = STEP_FOR_ORDER.get(record.order, 1e-2)
    tolerance = 20 * h ** max(record.order, 1)
    return dict(step_size=h), max(tolerance, 1e-12 if dtype == torch.float64 else 2e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("direction", ["forward", "backward"])
@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: p.name)
@pytest.mark.parametrize("name", EXPLICIT)
def test_matches_the_analytic_solution(name, problem, direction, dtype):
    times = np.linspace(0.0, 1.0, 5) if direction == "forward" else np.linspace(1.0, 0.0, 5)
    # Backward runs start from the exact state at t=1 and must recover the state at t=0.
    y_start = problem.exact(times[0], 0.0, problem.y0)
    controls, tolerance = _controls(name, dtype)
    ys = node_rl.solve(problem.func, torch.tensor(y_start, dtype=dtype), torch.tensor(times, dtype=dtype),
                       name, **controls)
    assert ys.shape == (5, len(problem.y0)) and ys.dtype == dtype
    expected = exact_path(problem, times, times[0], y_start)
    error = np.abs(ys.double().numpy() - expected).max()
    assert error <= tolerance, f"{name} on {problem.name}: max error {error:.3g} > {tolerance:.3g}"


def _final_error(name, problem, steps):
    y0 = torch.tensor(problem.y0, dtype=torch.float64)
    ys = node_rl.solve(problem.func, y0, torch.tensor([0.0, 1.0], dtype=torch.float64), name,
                       options={"steps": steps})
    return float(np.abs(ys[-1].numpy() - problem.exact(1.0, 0.0, problem.y0)).max())


@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: p.name)
@pytest.mark.parametrize("name,order,steps", [("euler", 1, 64), ("midpoint", 2, 32), ("rk4", 4, 8)])
def test_convergence_order_when_halving_the_step(name, order, steps, problem):
    coarse, fine = _final_error(name, problem, steps), _final_error(name, problem, 2 * steps)
    measured = math.log2(coarse / fine)
    assert abs(measured - order) <= 0.3, f"{name}: measured order {measured:.3f}, expected {order}"


@pytest.mark.parametrize("name,expected", [
    ("euler", lambda h: 1 + h),
    ("midpoint", lambda h: 1 + h + h ** 2 / 2),
    ("rk4", lambda h: 1 + h + h ** 2 / 2 + h ** 3 / 6 + h ** 4 / 24),
])
def test_one_step_is_the_method_s_taylor_polynomial(name, expected):
    # For y' = y one step of an order-p Runge-Kutta method is the degree-p Taylor polynomial of exp(h).
    h = 0.3
    ys = node_rl.solve(lambda t, y: y, torch.ones(1, dtype=torch.float64),
                       torch.tensor([0.0, h], dtype=torch.float64), name)
    assert float(ys[-1]) == pytest.approx(expected(h), rel=1e-15)


def test_every_requested_time_is_hit_exactly():
    # y' = t integrates exactly under midpoint, so any interpolation at outputs would show.
    times = torch.tensor([0.0, 0.25, 1.0, 1.7, 1.75], dtype=torch.float64)
    ys, stats = node_rl.solve(lambda t, y: t.expand_as(y), torch.zeros(1, dtype=torch.float64), times,
                              "midpoint", step_size=0.3, return_stats=True)
    torch.testing.assert_close(ys[:, 0], times ** 2 / 2, rtol=0, atol=1e-15)
    # ceil(0.25/0.3) + ceil(0.75/0.3) + ceil(0.7/0.3) + ceil(0.05/0.3) steps.
    assert stats.steps == 1 + 3 + 3 + 1 and stats.nfe == 2 * 8 and stats.rejected == 0


def test_steps_option_sets_steps_per_output_interval():
    times = torch.linspace(0.0, 2.0, 4)
    ys, stats = node_rl.solve(lambda t, y: -y, torch.ones(2), times, "rk4", options={"steps": 5}, return_stats=True)
    assert stats.steps == 15 and stats.nfe == 60
    torch.testing.assert_close(ys[:, 0], torch.exp(-times), rtol=1e-4, atol=1e-6)


def test_any_state_shape_is_integrated_elementwise():
    y0 = torch.rand(2, 3, 4, dtype=torch.float64)
    for name in ("rk4", "dopri5", "torchode:tsit5"):
        ys = node_rl.solve(lambda t, y: -y, y0, torch.tensor([0.0, 1.0], dtype=torch.float64), name,
                           options={"steps": 40} if name == "rk4" else None)
        assert ys.shape == (2, 2, 3, 4)
        torch.testing.assert_close(ys[-1], y0 * math.exp(-1.0), rtol=1e-6, atol=1e-8)


def test_torchdiffeq_explicit_adams_is_still_broken():
    # If this starts failing, torchdiffeq fixed its Adams-Bashforth: drop it from KNOWN_BROKEN.
    t = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)
    errors = []
    for h in (0.05, 0.01):
        ys = node_rl.solve(lambda t, y: -y, torch.ones(1, dtype=torch.float64), t, "torchdiffeq:explicit_adams",
                           step_size=h)
        errors.append(float((ys[:, 0] - torch.exp(-t)).abs().max()))
    assert errors[1] > errors[0], errors
