"""The backsolve adjoint: a backward solve that cannot finish raises SolverError too.

The forward solve of ``solve(..., "torchdiffeq:dopri5", adjoint="backsolve")`` has always turned
torchdiffeq's AssertionErrors into SolverErrors; these tests hold the backward (adjoint)
solve, run by torchdiffeq inside ``loss.backward()``, to the same, without changing a
gradient, and leave ``node_rl.odeint_adjoint`` with torchdiffeq's own kind of error. The in-house
dopri5's backward solve says the same (the ``IN_HOUSE`` tests below).
"""

import pytest
import torch

import node_rl
from node_rl.solvers import SolverError

F64 = torch.float64
T = torch.tensor([0.0, 1.0], dtype=F64)


class Decay(torch.nn.Module):
    """dy/dt = -k y. From y0 = 0 the forward solve is trivial (y stays 0, the step grows
    tenfold per step: 7 steps), but the adjoint decays at rate k backwards (about 60 steps)."""

    def __init__(self, k=20.0):
        super().__init__()
        self.k = torch.nn.Parameter(torch.tensor(k, dtype=F64))

    def forward(self, t, y):
        return -self.k * y


class Pole(torch.nn.Module):
    """dy/dt = s y / (t - 0.3). From y0 = 0 the forward solve is again trivial, but the
    adjoint grows like 1 / (t - 0.3) as the backward solve approaches t = 0.3, where its
    step size underflows."""

    def __init__(self):
        super().__init__()
        self.s = torch.nn.Parameter(torch.tensor(1.0, dtype=F64))

    def forward(self, t, y):
        return self.s * y / (t - 0.3)


def test_a_backward_step_budget_exhausted_is_a_solver_error():
    y0 = torch.zeros(3, dtype=F64, requires_grad=True)
    ys, stats = node_rl.solve(Decay(), y0, T, "torchdiffeq:dopri5", adjoint="backsolve", options={"max_num_steps": 20},
                              return_stats=True)
    assert stats.steps + stats.rejected < 20  # the forward solve is well within the budget
    with pytest.raises(SolverError, match=r"torchdiffeq:dopri5: solve stopped at t=.*step budget exhausted in the "
                                          r"backward \(adjoint\) solve.*max_num_steps") as caught:
        ys[-1].sum().backward()
    error = caught.value
    assert error.budget and error.method == "torchdiffeq:dopri5"
    assert 0.0 < error.t < 1.0  # how far the backward solve (from t=1 down to 0) got
    assert isinstance(error.__cause__, AssertionError)  # torchdiffeq's own, kept as the cause


def test_a_backward_step_size_underflow_is_a_solver_error():
    y0 = torch.zeros(2, dtype=F64, requires_grad=True)
    ys = node_rl.solve(Pole(), y0, T, "torchdiffeq:dopri5", adjoint="backsolve", rtol=1e-4, atol=1e-6)
    with pytest.raises(SolverError, match=r"step size underflow in the backward \(adjoint\) solve") as caught:
        ys[-1].sum().backward()
    assert caught.value.t == pytest.approx(0.3, abs=1e-6)
    assert caught.value.finite and not caught.value.budget


class Push(torch.nn.Module):
    """dy/dt = s c with s = 0: the forward solve stays at y0, but the gradient of s accumulates
    -c per unit of time in the backward solve, which overflows it with every step accepted
    (a constant derivative has no error estimate to speak of)."""

    def __init__(self, c=1e307):
        super().__init__()
        self.c = c
        self.s = torch.nn.Parameter(torch.tensor(0.0, dtype=F64))

    def forward(self, t, y):
        return self.s * self.c * torch.ones_like(y)


def test_a_backward_adjoint_state_that_became_non_finite_is_a_solver_error():
    y0 = torch.zeros(1, dtype=F64, requires_grad=True)
    # first_step: torchdiffeq's own first-step selection makes the step nan on this field (an underflow instead).
    ys = node_rl.solve(Push(), y0, torch.tensor([0.0, 100.0], dtype=F64), "torchdiffeq:dopri5", adjoint="backsolve",
                       options={"first_step": 0.5})
    with pytest.raises(SolverError) as caught:
        ys[-1].sum().backward()
    error = caught.value
    assert error.cause == "the adjoint state became non-finite (nan or inf) in the backward (adjoint) solve"
    assert not error.finite and not error.budget and 0.0 < error.t < 100.0
    assert isinstance(error.__cause__, AssertionError) and "non-finite values in state" in str(error.__cause__)


def test_node_rl_odeint_adjoint_keeps_torchdiffeq_s_own_backward_error():
    y0 = torch.zeros(3, dtype=F64, requires_grad=True)
    ys = node_rl.odeint_adjoint(Decay(), y0, T, method="adaptive_heun", options={"max_num_steps": 20})
    with pytest.raises(AssertionError, match=r"max_num_steps exceeded"):
        ys[-1].sum().backward()


def test_in_house_backward_failures_say_so():
    y0 = torch.zeros(3, dtype=F64, requires_grad=True)
    ys, stats = node_rl.solve(Decay(), y0, T, "dopri5", adjoint="backsolve", options={"max_num_steps": 20},
                              return_stats=True)
    assert stats.steps + stats.rejected < 20
    with pytest.raises(SolverError, match=r"dopri5: solve stopped at t=.*in the backward \(adjoint\) solve: "
                                          r"step budget exhausted.*max_num_steps") as caught:
        ys[-1].sum().backward()
    assert caught.value.budget and 0.0 < caught.value.t < 1.0
    ys = node_rl.solve(Pole(), torch.zeros(2, dtype=F64, requires_grad=True), T, "dopri5", adjoint="backsolve",
                       rtol=1e-4, atol=1e-6)
    with pytest.raises(SolverError, match=r"in the backward \(adjoint\) solve: step size underflow") as caught:
        ys[-1].sum().backward()
    assert caught.value.t == pytest.approx(0.3, abs=1e-3) and caught.value.finite
    ys = node_rl.solve(Push(), torch.zeros(1, dtype=F64, requires_grad=True), torch.tensor([0.0, 100.0], dtype=F64),
                       "dopri5", adjoint="backsolve", options={"first_step": 0.5})
    with pytest.raises(SolverError, match=r"in the backward \(adjoint\) solve: the state became non-finite"):
        ys[-1].sum().backward()
    # node_rl.odeint_adjoint, served in-house: torchdiffeq's kind of error, ours as its cause.
    ys = node_rl.odeint_adjoint(Decay(), torch.zeros(3, dtype=F64, requires_grad=True), T,
                                options={"max_num_steps": 20})
    with pytest.raises(AssertionError, match=r"in the backward \(adjoint\) solve: step budget exhausted") as caught:
        ys[-1].sum().backward()
    assert isinstance(caught.value.__cause__, SolverError)


def test_the_user_s_own_assertion_in_the_backward_solve_is_not_rewritten():
    calls = []

    class Checked(Decay):
        def forward(self, t, y):
            calls.append(t)
            assert len(calls) < 100, "my model invariant broke"
            return super().forward(t, y)

    ys = node_rl.solve(Checked(k=1.0), torch.ones(3, dtype=F64, requires_grad=True), T, "dopri5",
                       adjoint="backsolve")
    assert len(calls) < 100
    with pytest.raises(AssertionError, match="my model invariant broke"):
        ys[-1].sum().backward()


def _gradients(adjoint, retain=False):
    torch.manual_seed(0)
    field = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)).to(F64)
    y0 = torch.randn(4, 2, dtype=F64, requires_grad=True)
    t = torch.tensor([0.0, 0.4, 1.0], dtype=F64, requires_grad=True)
    ys = node_rl.solve(lambda t, y: field(y) * torch.cos(t), y0, t, "dopri5", adjoint=adjoint,
                       adjoint_params=tuple(field.parameters()) if adjoint else None, rtol=1e-10, atol=1e-12)
    loss = (ys ** 2).sum()
    inputs = (y0, t, *field.parameters())
    grads = torch.autograd.grad(loss, inputs, retain_graph=retain)
    if retain:  # a second pass through the retained graph gives the same gradients
        again = torch.autograd.grad(loss, inputs)
        assert all(torch.equal(a, b) for a, b in zip(grads, again))
    return grads


def test_backsolve_gradients_are_those_of_backpropagation_through_the_solver():
    for through, adjoint in zip(_gradients(None), _gradients("backsolve", retain=True)):
        torch.testing.assert_close(adjoint, through, rtol=1e-6, atol=1e-6)


def test_backsolve_gradients_are_torchdiffeq_s_own_bit_for_bit():
    import torchdiffeq

    field = Decay(k=1.5)
    y0 = torch.linspace(-1.0, 1.0, 5, dtype=F64).requires_grad_(True)
    t = torch.tensor([0.0, 0.5, 2.0], dtype=F64)
    ours = torch.autograd.grad(node_rl.solve(field, y0, t, "torchdiffeq:dopri5", adjoint="backsolve").sum(),
                               (y0, field.k))
    theirs = torch.autograd.grad(torchdiffeq.odeint_adjoint(field, y0, t, method="dopri5",
                                                            options={"max_num_steps": 100_000}).sum(),
                                 (y0, field.k))
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))
    # The in-house dopri5's own adjoint: torchdiffeq's steps, other rounding.
    in_house = torch.autograd.grad(node_rl.solve(field, y0, t, "dopri5", adjoint="backsolve").sum(), (y0, field.k))
    for a, b in zip(in_house, theirs):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_no_gradient_wanted_no_wrapper():
    with torch.no_grad():
        ys = node_rl.solve(Decay(), torch.ones(3, dtype=F64), T, "dopri5", adjoint="backsolve")
    assert ys.grad_fn is None


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="torch sees no CUDA device")
def test_a_backward_step_budget_exhausted_on_cuda_is_a_solver_error():
    # On CUDA the autograd engine runs the backward pass on a device thread of its own: torchdiffeq's
    # assertion must still reach the translation with its traceback (which names torchdiffeq).
    y0 = torch.zeros(3, dtype=F64, device="cuda", requires_grad=True)
    t = T.to("cuda")
    ys = node_rl.solve(Decay().to("cuda"), y0, t, "torchdiffeq:dopri5", adjoint="backsolve",
                       options={"max_num_steps": 20})
    with pytest.raises(SolverError, match=r"step budget exhausted in the backward \(adjoint\) solve") as caught:
        ys[-1].sum().backward()
    assert caught.value.budget and 0.0 < caught.value.t < 1.0
