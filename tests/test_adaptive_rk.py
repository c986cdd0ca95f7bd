"""The in-house adaptive pairs (dopri5, bosh3, tsit5): torchdiffeq's steps, their orders, their dense
output, their failures, and which requests go to torchdiffeq instead."""

import math

import pytest
import torch
import torchdiffeq

import node_rl
from node_rl import solvers
from node_rl.solvers import SolverError
from problems import Counted, van_der_pol_mu2

F64 = torch.float64
PAIRS = ("dopri5", "bosh3", "tsit5")
ORDERS = {"dopri5": 5, "bosh3": 3, "tsit5": 5}


def forced(t, y):
    return -y * torch.cos(t) + torch.sin(3 * t)


torch.manual_seed(0)
_NET = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 4)).double()

CASES = {
    "van der pol": (van_der_pol_mu2, torch.tensor([[2.0, 0.0], [1.0, 0.5]], dtype=F64)),
    "forced, time-dependent": (forced, torch.randn(3, 4, dtype=F64)),
    "mlp": (lambda t, y: _NET(y), torch.randn(5, 4, dtype=F64)),
}
TIMES = {"increasing": torch.linspace(0, 5, 7, dtype=F64), "decreasing": torch.linspace(3, -2, 4, dtype=F64)}
OPTIONS = {"defaults": None, "first and max step": {"first_step": 0.3, "max_step": 0.4},
           "controller factors": {"safety": 0.8, "ifactor": 5.0, "dfactor": 0.3},
           "max norm": {"norm": lambda x: x.abs().max()}}


@pytest.mark.parametrize("options", OPTIONS.values(), ids=OPTIONS.keys())
@pytest.mark.parametrize("times", TIMES.values(), ids=TIMES.keys())
@pytest.mark.parametrize("case", CASES.values(), ids=CASES.keys())
@pytest.mark.parametrize("name", ["dopri5", "bosh3"])
def test_the_steps_are_torchdiffeq_s(name, case, times, options):
    field, y0 = case
    theirs, ours = Counted(field), Counted(field)
    with torch.no_grad():
        want = torchdiffeq.odeint(theirs, y0, times, rtol=1e-6, atol=1e-8, method=name, options=options)
        got, stats = node_rl.solve(ours, y0, times, name, rtol=1e-6, atol=1e-8, options=options, return_stats=True)
    assert ours.calls == theirs.calls == stats.nfe  # the same attempted steps (and so the same accepted ones)
    if name == "dopri5":  # the same steps and interpolant, rounded differently
        torch.testing.assert_close(got, want, rtol=1e-11, atol=1e-11)
    else:  # bosh3 interpolates with the cubic Hermite, torchdiffeq with a quartic through a poorer midpoint
        exact = node_rl.solve(field, y0, times, "dopri5", rtol=1e-12, atol=1e-12)
        assert float((got - exact).abs().max()) <= float((want - exact).abs().max())


@pytest.mark.parametrize("name", ["dopri5", "bosh3"])
def test_float32_steps_are_torchdiffeq_s_where_the_tolerance_is_above_rounding(name):
    net = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 4))
    cases = [(van_der_pol_mu2, CASES["van der pol"][1]), (forced, CASES["forced, time-dependent"][1]),
             (lambda t, y: net(y), CASES["mlp"][1])]
    for field, y0 in cases:
        theirs, ours = Counted(field), Counted(field)
        times = torch.linspace(0, 5, 7)
        with torch.no_grad():
            want = torchdiffeq.odeint(theirs, y0.float(), times, rtol=1e-4, atol=1e-6, method=name)
            got = node_rl.solve(ours, y0.float(), times, name, rtol=1e-4, atol=1e-6)
        assert ours.calls == theirs.calls
        if name == "dopri5":  # the same steps; float32 rounding, amplified along the solution, within the tolerance
            torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-4)
        else:  # bosh3's cubic Hermite against torchdiffeq's quartic: no less accurate
            exact = node_rl.solve(field, y0.float(), times, "dopri5", rtol=1e-7, atol=1e-7)
            assert float((got - exact).abs().max()) <= float((want - exact).abs().max()) + 1e-4


def _fixed_step_error(name, steps, dense=False):
    """Largest error at the step ends (or, through the dense output, at the steps' middles) of
    y' = -2 t y^2, y(0) = 1, whose solution is 1 / (1 + t^2), with every step of size 1/steps on [0, 2]
    (min_step = max_step forces it, and accepts it)."""
    h = 2.0 / steps
    ends = torch.linspace(0, 2, steps + 1, dtype=F64)
    times = torch.cat([ends[:1], ends[:-1] + h / 2]) if dense else ends
    options = {"first_step": h, "min_step": h, "max_step": h}
    got = node_rl.solve(lambda t, y: -2 * t * y * y, torch.ones(1, dtype=F64), times, name, rtol=1e-3, atol=1e-3,
                        options=options)
    return float((got[:, 0] - 1 / (1 + times ** 2)).abs().max())


@pytest.mark.parametrize("name", PAIRS)
def test_each_pair_converges_at_its_order(name):
    # The observed order of the global error, halving a fixed step: checks the tableau's coefficients.
    errors = [_fixed_step_error(name, n) for n in (16, 32)]
    observed = math.log2(errors[0] / errors[1])
    assert ORDERS[name] - 0.4 < observed < ORDERS[name] + 0.8, (errors, observed)


@pytest.mark.parametrize("name", PAIRS)
def test_the_dense_output_between_steps_is_accurate(name):
    # Outputs at the middle of every step come from the interpolant: its error shrinks at order >= 3.
    errors = [_fixed_step_error(name, n, dense=True) for n in (16, 32)]
    assert math.log2(errors[0] / errors[1]) > 2.8, errors
    assert errors[1] < 1e-5


@pytest.mark.parametrize("name", PAIRS)
def test_accuracy_against_the_analytic_solution(name):
    # The harmonic oscillator, many outputs (most from the interpolant), forward and backward in time.
    omega = 2.0
    field = lambda t, y: torch.stack([y[..., 1], -omega ** 2 * y[..., 0]], -1)  # noqa: E731
    for times in (torch.linspace(0, 6, 41, dtype=F64), torch.linspace(6, 0, 41, dtype=F64)):
        exact = lambda s: torch.stack([torch.cos(omega * s), -omega * torch.sin(omega * s)], -1)  # noqa: E731
        got = node_rl.solve(field, exact(times[0]), times, name, rtol=1e-8, atol=1e-10)
        assert float((got - exact(times)).abs().max()) < 1e-6


@pytest.mark.parametrize("name", PAIRS)
def test_backprop_through_the_solver_matches_torchdiffeq_s_gradient(name):
    weight = torch.tensor([[0.0, 1.0], [-1.0, -0.2]], dtype=F64, requires_grad=True)
    y0 = torch.tensor([1.0, 0.5], dtype=F64, requires_grad=True)
    times = torch.linspace(0, 3, 4, dtype=F64)
    field = lambda t, y: torch.tanh(y @ weight.T)  # noqa: E731
    ours = torch.autograd.grad(node_rl.solve(field, y0, times, name, rtol=1e-9, atol=1e-11).square().sum(),
                               (y0, weight))
    theirs = torch.autograd.grad(torchdiffeq.odeint(field, y0, times, rtol=1e-11, atol=1e-12).square().sum(),
                                 (y0, weight))
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    checkpointed = torch.autograd.grad(
        node_rl.solve(field, y0, times, name, rtol=1e-9, atol=1e-11, adjoint="checkpoint").square().sum(),
        (y0, weight))
    for a, b in zip(checkpointed, ours):  # each output interval solved on its own: other steps
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_the_block_solves_with_the_in_house_dopri5():
    block = node_rl.LatentODEBlock(4, 3, latent_dim=5, hidden=8, method="dopri5", rtol=1e-5, atol=1e-7)
    x = torch.randn(6, 4)
    out = block(x)
    assert out.shape == (6, 3) and torch.isfinite(out).all()
    out.sum().backward()
    assert all(p.grad is not None for p in block.parameters())


def test_what_the_stepper_does_not_serve_goes_to_torchdiffeq():
    field, y0 = CASES["forced, time-dependent"]
    times = TIMES["increasing"]
    # step_t is torchdiffeq's: the same bits as torchdiffeq:dopri5.
    options = {"step_t": torch.tensor([0.5, 1.5], dtype=F64)}
    assert torch.equal(node_rl.solve(field, y0, times, "dopri5", options=options),
                       node_rl.solve(field, y0, times, "torchdiffeq:dopri5", options=options))
    # A gradient with respect to t: torchdiffeq's tensor step sizes carry it.
    t = times.clone().requires_grad_(True)
    node_rl.solve(field, y0, t, "dopri5").sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad).all()
    with pytest.raises(ValueError, match="tsit5 gives gradients with respect to t in no adjoint mode"):
        node_rl.solve(field, y0, times.clone().requires_grad_(True), "tsit5")
    with pytest.raises(ValueError, match=r"tsit5 does not take options \['step_t'\]"):
        node_rl.solve(field, y0, times, "tsit5", options=options)


@pytest.mark.parametrize("name", PAIRS)
def test_failures_are_solver_errors_that_say_what_happened(name):
    with pytest.raises(SolverError, match="step size underflow") as caught:  # y' = y^2 blows up at t = 1
        node_rl.solve(lambda t, y: y * y, torch.ones(1, dtype=F64), torch.tensor([0.0, 2.0], dtype=F64), name)
    assert caught.value.finite and caught.value.t == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(SolverError, match=r"step budget exhausted: 3 attempted steps toward the output at t=100; "
                                          r"raise options\['max_num_steps'\]") as caught:
        node_rl.solve(lambda t, y: -y, torch.ones(1), torch.tensor([0.0, 100.0]), name, options={"max_num_steps": 3})
    assert caught.value.budget
    # A derivative that ignores y has no error estimate: the overflowing step passes it, the check catches it.
    with pytest.raises(SolverError, match="the state became non-finite") as caught:
        node_rl.solve(lambda t, y: torch.full_like(y, 1e308), torch.full((1,), 1e308, dtype=F64),
                      torch.tensor([0.0, 10.0], dtype=F64), name)
    assert not caught.value.finite
    with pytest.raises(SolverError, match="func returned a non-finite value"):
        node_rl.solve(lambda t, y: y * float("nan"), torch.ones(2), torch.tensor([0.0, 1.0]), name)


def test_the_registry_says_which_are_in_house():
    assert all(solvers.info(name).backend == "node_rl" for name in PAIRS)
    # torchdiffeq's options, and the in-house per_row
    assert solvers.info("dopri5").options == solvers.info("torchdiffeq:dopri5").options + ("per_row",)


@pytest.mark.parametrize("name", PAIRS)
def test_solve_s_backsolve_is_in_house_and_matches_the_other_gradient_modes(name):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2)).double()
    field = lambda t, y: net(y)  # noqa: E731
    y0 = torch.randn(3, 2, dtype=F64, requires_grad=True)
    times = torch.linspace(0, 2, 4, dtype=F64)
    grads = {}
    for method, adjoint in ((name, None), (name, "backsolve"), ("torchdiffeq:dopri5", "backsolve")):
        ys = node_rl.solve(field, y0, times, method, adjoint=adjoint, adjoint_params=tuple(net.parameters()),
                           rtol=1e-8, atol=1e-10)
        grads[method, adjoint] = torch.autograd.grad(ys.square().sum(), (y0, *net.parameters()))
    for a, b in zip(grads[name, "backsolve"], grads[name, None]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    if name == "dopri5":  # torchdiffeq's odeint_adjoint, step for step
        for a, b in zip(grads[name, "backsolve"], grads["torchdiffeq:dopri5", "backsolve"]):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def _rows_of_different_stiffness(sign=-1.0):
    """Rows of y' = sign lam (y - cos t), lam from 1 to 100: the steps are set by accuracy, not by stability
    (where a step's rounding decides between acceptance and rejection, a row's steps can differ with it);
    sign +1 is the stable direction for a decreasing solve."""
    lam = sign * torch.logspace(0, 2, 6, dtype=F64)
    return lam, (lambda t, y: lam[:, None] * (y - torch.cos(t))), torch.zeros(6, 2, dtype=F64)


@pytest.mark.parametrize("times", [torch.linspace(0, 2, 9, dtype=F64), torch.linspace(2, -1, 4, dtype=F64)],
                         ids=["increasing, outputs closer than steps", "decreasing"])
@pytest.mark.parametrize("name", PAIRS)
def test_per_row_steps_are_each_row_s_own(name, times):
    lam, field, y0 = _rows_of_different_stiffness(sign=-1.0 if times[-1] > times[0] else 1.0)
    y0 = y0 + torch.arange(6, dtype=F64)[:, None] / 10
    ys, stats = node_rl.solve(field, y0, times, name, rtol=1e-6, atol=1e-9, options={"per_row": True},
                              return_stats=True)
    assert stats.steps.shape == (6,) and bool((stats.steps[1:] >= stats.steps[:-1]).all())  # faster rows step more
    for i in range(6):
        alone, alone_stats = node_rl.solve(lambda t, y, i=i: lam[i] * (y - torch.cos(t)), y0[i:i + 1], times, name,
                                           rtol=1e-6, atol=1e-9, return_stats=True)
        assert (int(stats.steps[i]), int(stats.rejected[i]), int(stats.nfe[i])) == (
            alone_stats.steps, alone_stats.rejected, alone_stats.nfe)
        torch.testing.assert_close(ys[:, i], alone[:, 0], rtol=1e-10, atol=1e-10)


def test_per_row_steps_cost_fewer_evaluations_than_shared_ones():
    _, field, y0 = _rows_of_different_stiffness()
    times = torch.linspace(0, 2, 3, dtype=F64)
    _, per_row = node_rl.solve(field, y0, times, "dopri5", options={"per_row": True}, return_stats=True)
    _, shared = node_rl.solve(field, y0, times, "dopri5", return_stats=True)
    assert int(per_row.nfe.sum()) < shared.nfe * len(y0)


def test_per_row_gradients_are_each_row_s_own():
    lam, _, y0 = _rows_of_different_stiffness()
    scale = torch.ones(6, dtype=F64, requires_grad=True)
    times = torch.linspace(0, 1, 3, dtype=F64)
    ys = node_rl.solve(lambda t, y: (scale * lam)[:, None] * (y - torch.cos(t)), y0, times, "tsit5",
                       options={"per_row": True})
    (grad,) = torch.autograd.grad(ys[-1].sum(), scale)
    for i in (0, 5):
        s = torch.ones((), dtype=F64, requires_grad=True)
        alone = node_rl.solve(lambda t, y, i=i, s=s: (s * lam[i]) * (y - torch.cos(t)), y0[i:i + 1], times, "tsit5")
        torch.testing.assert_close(torch.autograd.grad(alone[-1].sum(), s)[0], grad[i], rtol=1e-10, atol=1e-12)
    checkpointed = node_rl.solve(lambda t, y: (scale * lam)[:, None] * (y - torch.cos(t)), y0, times, "tsit5",
                                 options={"per_row": True}, adjoint="checkpoint")
    torch.testing.assert_close(torch.autograd.grad(checkpointed[-1].sum(), scale)[0], grad, rtol=1e-5, atol=1e-8)


def test_per_row_requests_it_cannot_serve_are_refused():
    _, field, y0 = _rows_of_different_stiffness()
    times = torch.linspace(0, 1, 3, dtype=F64)
    with pytest.raises(ValueError, match="per_row'\\] works with adjoint=None and adjoint='checkpoint'"):
        node_rl.solve(field, y0, times, "dopri5", options={"per_row": True}, adjoint="backsolve", adjoint_params=())
    with pytest.raises(ValueError, match="takes no options\\['norm'\\]"):
        node_rl.solve(field, y0, times, "dopri5", options={"per_row": True, "norm": lambda x: x.abs().max()})
    with pytest.raises(ValueError, match="served by the in-house stepper only"):
        node_rl.solve(field, y0, times, "dopri5", options={"per_row": True, "step_t": torch.tensor([0.5], dtype=F64)})
    with pytest.raises(TypeError, match="must be True or False"):
        node_rl.solve(field, y0, times, "dopri5", options={"per_row": 1})
    with pytest.raises(SolverError, match="step budget exhausted"):
        node_rl.solve(field, y0, times, "dopri5", options={"per_row": True, "max_num_steps": 5})
