"""Fields that differentiate inside their forward (issue 39, item 1).

A Hamiltonian network takes ``torch.autograd.grad`` of its energy with respect to ``y`` with
``create_graph=True`` and never enables gradients itself, because torchdiffeq never disables them. Every
method family must give such a field what torchdiffeq gives it, in the forward pass (values), in backprop
(``adjoint=None``, ``"checkpoint"``) and through the adjoint, against torchdiffeq's values and gradients;
where torchdiffeq has no counterpart (tsit5, per-row steps, the implicit methods) against torchdiffeq's
dopri5 at tight tolerances. A family that cannot serve such a field refuses it in one line.
"""

from __future__ import annotations

import functools

import pytest
import torch
import torchdiffeq
from torch import nn

import node_rl
from node_rl.solvers import Event, SolverError

DTYPE = torch.float64
TIMES = torch.linspace(0.0, 1.0, 5, dtype=DTYPE)
TIGHT = dict(rtol=1e-11, atol=1e-13)


class HNN(nn.Module):
    """The issue's field: ``dy/dt = J grad H(y)``, with ``grad H`` by autograd and gradients never enabled here."""

    def __init__(self, dim: int = 2, hidden: int = 12, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.energy = nn.Sequential(nn.Linear(dim, hidden), nn.Tanh(), nn.Linear(hidden, 1)).to(DTYPE)
        self.half = dim // 2
        self.calls = 0

    def forward(self, t, y):
        self.calls += 1
        grad_h = torch.autograd.grad(self.energy(y).sum(), y, create_graph=True)[0]
        return torch.cat([grad_h[..., self.half:], -grad_h[..., :self.half]], -1)


class SelfEnablingHNN(HNN):
    """The same field written for torchdiffeq's ``odeint_adjoint``, whose forward solve runs under no_grad."""

    def forward(self, t, y):
        with torch.enable_grad():
            return super().forward(t, y if y.requires_grad else y.detach().requires_grad_(True))


def initial_state(rows: int = 3, dim: int = 2, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(rows, dim, dtype=DTYPE, generator=generator).requires_grad_(True)


def values_and_gradients(solver, field, y0):
    """The solution at every time, and the gradients of a weighted sum of it for ``y0`` and the parameters."""
    ys = solver(field, y0)
    weights = torch.linspace(0.5, 1.5, ys.numel(), dtype=DTYPE).view_as(ys)
    inputs = (y0, *field.parameters())
    # The energy's last bias moves no slope: its gradient is zero (None from autograd).
    grads = torch.autograd.grad((ys * weights).sum(), inputs, allow_unused=True)
    return ys.detach(), [torch.zeros_like(x) if g is None else g.detach() for g, x in zip(grads, inputs)]


@functools.lru_cache(maxsize=None)
def reference(dim: int = 2):
    """torchdiffeq's dopri5 at tight tolerances: values and backprop gradients (never modified: kept)."""
    return values_and_gradients(lambda f, y: torchdiffeq.odeint(f, y, TIMES, method="dopri5", **TIGHT),
                                HNN(dim), initial_state(dim=dim))


def assert_close(got, want, rtol, atol):
    (ys, grads), (ys_ref, grads_ref) = got, want
    torch.testing.assert_close(ys, ys_ref, rtol=rtol, atol=atol)
    for grad, grad_ref in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(grad, grad_ref, rtol=rtol, atol=atol)


# odeint: the drop-in.

def test_the_issues_call_is_torchdiffeqs():
    # It failed at the second evaluation: the first-step probe ran under no_grad.
    ours, theirs = HNN(), HNN()
    got = values_and_gradients(lambda f, y: node_rl.odeint(f, y, TIMES), ours, initial_state(rows=8))
    want = values_and_gradients(lambda f, y: torchdiffeq.odeint(f, y, TIMES), theirs, initial_state(rows=8))
    assert ours.calls == theirs.calls
    torch.testing.assert_close(got[0], want[0], rtol=1e-10, atol=1e-12)
    # torchdiffeq's first step carries a gradient (its size is computed from y0 and f0 with autograd on),
    # which moves the solution by the truncation error only: a difference of the order of rtol.
    assert_close(got, want, rtol=1e-6, atol=1e-8)


ADAPTIVE = dict(rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("method", ["dopri5", "bosh3"])
def test_odeint_adaptive_backprop_takes_torchdiffeqs_steps(method):
    ours, theirs = HNN(), HNN()
    got = values_and_gradients(lambda f, y: node_rl.odeint(f, y, TIMES, method=method, **ADAPTIVE), ours,
                               initial_state())
    want = values_and_gradients(lambda f, y: torchdiffeq.odeint(f, y, TIMES, method=method, **ADAPTIVE), theirs,
                                initial_state())
    assert ours.calls == theirs.calls
    if method == "dopri5":  # bosh3 interpolates inside a step otherwise (test_adaptive_rk.py)
        assert_close(got, want, rtol=1e-9, atol=1e-11)
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


def test_odeint_tsit5_backprop_against_torchdiffeqs_dopri5():
    got = values_and_gradients(lambda f, y: node_rl.odeint(f, y, TIMES, method="tsit5", rtol=1e-9, atol=1e-11),
                               HNN(), initial_state())
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("method", ["dopri5", "bosh3"])
def test_odeint_adjoint_in_house_against_torchdiffeqs_adjoint(method):
    # torchdiffeq's own odeint_adjoint needs the field to enable gradients itself; the in-house one does not.
    got = values_and_gradients(lambda f, y: node_rl.odeint_adjoint(f, y, TIMES, method=method, **ADAPTIVE),
                               HNN(), initial_state())
    want = values_and_gradients(lambda f, y: torchdiffeq.odeint_adjoint(f, y, TIMES, method=method, **ADAPTIVE),
                                SelfEnablingHNN(), initial_state())
    if method == "dopri5":
        assert_close(got, want, rtol=1e-8, atol=1e-10)
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


def test_odeint_adjoint_tsit5_against_torchdiffeqs_dopri5():
    got = values_and_gradients(lambda f, y: node_rl.odeint_adjoint(f, y, TIMES, method="tsit5", rtol=1e-9,
                                                                   atol=1e-11), HNN(), initial_state())
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("method", ["euler", "midpoint", "rk4", "heun2", "heun3"])
def test_odeint_fixed_grid_against_torchdiffeq(method):
    options = {"step_size": 0.125}
    got = values_and_gradients(lambda f, y: node_rl.odeint(f, y, TIMES, method=method, options=options), HNN(),
                               initial_state())
    want = values_and_gradients(lambda f, y: torchdiffeq.odeint(f, y, TIMES, method=method, options=options),
                                HNN(), initial_state())
    assert_close(got, want, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("method, options", [("dopri5", None), ("tsit5", None), ("rk4", {"step_size": 0.125})])
def test_odeint_under_no_grad_gives_the_values_with_gradients(method, options):
    # torchdiffeq itself cannot run this field under no_grad; the in-house paths give it gradients inside.
    with torch.no_grad():
        ys = node_rl.odeint(HNN(), initial_state(), TIMES, method=method, options=options)
    torch.testing.assert_close(ys, node_rl.odeint(HNN(), initial_state(), TIMES, method=method,
                                                  options=options).detach(), rtol=1e-12, atol=1e-13)


def test_odeint_grid_constructor_is_called_as_torchdiffeq_calls_it():
    # A grid constructor is handed func: it may evaluate it, with gradients as the caller has them.
    def grid(func, y0, t):
        slope = func(t[0], y0)
        return torch.linspace(float(t[0]), float(t[-1]), 9 + int(slope.abs().sum() > 0), dtype=t.dtype)

    options = {"grid_constructor": grid}
    got = values_and_gradients(lambda f, y: node_rl.odeint(f, y, TIMES, method="rk4", options=options), HNN(),
                               initial_state())
    want = values_and_gradients(lambda f, y: torchdiffeq.odeint(f, y, TIMES, method="rk4", options=options),
                                HNN(), initial_state())
    assert_close(got, want, rtol=1e-12, atol=1e-13)


# solve: the library's own API.


def test_solve_dopri5_backprop_takes_torchdiffeqs_steps():
    ours, theirs = HNN(), HNN()
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, "dopri5", **ADAPTIVE), ours, initial_state())
    want = values_and_gradients(lambda f, y: torchdiffeq.odeint(f, y, TIMES, method="dopri5", **ADAPTIVE), theirs,
                                initial_state())
    assert ours.calls == theirs.calls
    assert_close(got, want, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("adjoint", [None, "checkpoint"])
@pytest.mark.parametrize("method", ["dopri5", "bosh3", "tsit5"])
def test_solve_adaptive_backprop_against_torchdiffeq(method, adjoint):
    # checkpoint solves each output interval on its own (its own first step): not torchdiffeq's steps.
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, method, adjoint=adjoint, **ADAPTIVE),
                               HNN(), initial_state())
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("method", ["dopri5", "bosh3", "tsit5"])
def test_solve_adaptive_backsolve_against_torchdiffeq(method):
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, method, adjoint="backsolve", **ADAPTIVE),
                               HNN(), initial_state())
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("adjoint", [None, "checkpoint"])
@pytest.mark.parametrize("method", ["dopri5", "bosh3", "tsit5"])
def test_solve_per_row_against_torchdiffeq(method, adjoint):
    # Per-row steps have their own first-step probe, evaluated row by row.
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, method, adjoint=adjoint,
                                                          options={"per_row": True}, **ADAPTIVE), HNN(),
                               initial_state())
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("adjoint", [None, "backsolve", "checkpoint"])
@pytest.mark.parametrize("method", ["euler", "midpoint"])
def test_solve_fixed_grid_against_torchdiffeq(method, adjoint):
    # Both step 0.125 from t[0], so the grids coincide; a fixed-grid adjoint is the same method backwards
    # on the same grid, as torchdiffeq's is.
    def ours(f, y):
        return node_rl.solve(f, y, TIMES, method, step_size=0.125, adjoint=adjoint)

    def theirs(f, y):
        odeint = torchdiffeq.odeint_adjoint if adjoint == "backsolve" else torchdiffeq.odeint
        return odeint(f, y, TIMES, method=method, options={"step_size": 0.125})

    want_field = SelfEnablingHNN() if adjoint == "backsolve" else HNN()
    assert_close(values_and_gradients(ours, HNN(), initial_state()),
                 values_and_gradients(theirs, want_field, initial_state()), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("adjoint", [None, "backsolve", "checkpoint"])
def test_solve_rk4_against_torchdiffeq(adjoint):
    # The in-house rk4 is the classical one (torchdiffeq's is the 3/8 rule): against the tight reference.
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, "rk4", step_size=0.025, adjoint=adjoint),
                               HNN(), initial_state())
    assert_close(got, reference(), rtol=1e-7, atol=1e-9)


IMPLICIT = dict(rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("adjoint", [None, "backsolve", "checkpoint"])
@pytest.mark.parametrize("method", ["radau5", "kvaerno5"])
def test_solve_implicit_batch_against_torchdiffeq(method, adjoint):
    # Two components per row: the Jacobians come from reverse passes, each through the field's own autograd.
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, method, adjoint=adjoint, **IMPLICIT),
                               HNN(), initial_state())
    assert_close(got, reference(), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("method", ["radau5", "kvaerno5"])
def test_solve_implicit_torch_func_jacobian_of_a_field_with_autograd_inside(method):
    # Four components per row: the Jacobians go through torch.func (vjp, vmap), the field's autograd inside it.
    field, y0 = HNN(dim=4), initial_state(dim=4)
    paths = []

    def solver(f, y):
        ys, stats = node_rl.solve(f, y, TIMES, method, return_stats=True, **IMPLICIT)
        paths.append(stats.jacobian_path)
        return ys

    assert_close(values_and_gradients(solver, field, y0), reference(dim=4), rtol=1e-6, atol=1e-8)
    assert paths == ["torch.func"]


@pytest.mark.parametrize("adjoint", [None, "backsolve"])
@pytest.mark.parametrize("method", ["radau5", "kvaerno5"])
def test_solve_implicit_single_row_on_the_host_path(method, adjoint):
    # One row takes the host path: func is called on torch views of NumPy arrays.
    def ours(f, y):
        return node_rl.solve(f, y[0], TIMES, method, adjoint=adjoint, **IMPLICIT)

    def theirs(f, y):
        return torchdiffeq.odeint(f, y[0], TIMES, method="dopri5", **TIGHT)

    assert_close(values_and_gradients(ours, HNN(), initial_state(rows=1)),
                 values_and_gradients(theirs, HNN(), initial_state(rows=1)), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("adjoint", [None, "backsolve"])
@pytest.mark.parametrize("method", ["backward_euler", "implicit_midpoint"])
def test_solve_fixed_step_implicit(method, adjoint):
    # Their adjoint is the discrete one: the same gradients as backprop; the values are within the method's error.
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, method, step_size=0.05, adjoint=adjoint,
                                                          rtol=1e-10, atol=1e-12), HNN(), initial_state())
    backprop = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, method, step_size=0.05, rtol=1e-10,
                                                               atol=1e-12), HNN(), initial_state())
    assert_close(got, backprop, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(got[0], reference()[0], rtol=0, atol=0.05 if method == "backward_euler" else 1e-3)


def test_solve_scipy_radau_backsolve_against_torchdiffeq():
    got = values_and_gradients(lambda f, y: node_rl.solve(f, y, TIMES, "scipy:Radau", adjoint="backsolve",
                                                          **IMPLICIT), HNN(), initial_state())
    assert_close(got, reference(), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("method", ["dopri5", "euler", "radau5", "kvaerno5"])
def test_solve_under_no_grad_and_inference_mode_gives_the_values_with_gradients(method):
    kwargs = dict(step_size=0.125) if method == "euler" else IMPLICIT
    want = node_rl.solve(HNN(), initial_state(), TIMES, method, **kwargs).detach()
    field, y0 = HNN(), initial_state()
    with torch.no_grad():
        torch.testing.assert_close(node_rl.solve(field, y0, TIMES, method, **kwargs), want, rtol=1e-12, atol=1e-13)
    with torch.inference_mode():
        torch.testing.assert_close(node_rl.solve(field, y0, TIMES, method, **kwargs), want, rtol=1e-12, atol=1e-13)


# Failures named as such.

class FailingHNN(HNN):
    """Returns nan past t = 0.5: the failure must be named as func's, not hidden by an autograd error."""

    def forward(self, t, y):
        slope = super().forward(t, y)
        return torch.where(t > 0.5, torch.full_like(slope, float("nan")), slope)


@pytest.mark.parametrize("method, kwargs", [("dopri5", {}), ("rk4", {"step_size": 0.125}), ("radau5", {})])
def test_a_non_finite_field_is_named(method, kwargs):
    with pytest.raises(SolverError, match="func returned a non-finite value"):
        node_rl.solve(FailingHNN(), initial_state(), TIMES, method, **kwargs)


def test_another_failure_of_the_field_is_raised_as_it_is():
    def broken(t, y):
        raise RuntimeError("the field's own error")

    for adjoint in (None, "backsolve"):
        with pytest.raises(RuntimeError, match="the field's own error"):
            node_rl.solve(broken, initial_state(), TIMES, "dopri5", adjoint=adjoint, adjoint_params=())


def one_line(error) -> str:
    message = str(error.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("call", [
    lambda y0: node_rl.solve(HNN(), y0, TIMES, "dopri5"),
    lambda y0: node_rl.solve(HNN(), y0, TIMES, "rk4", step_size=0.125),
    lambda y0: node_rl.solve(HNN(), y0, TIMES, "radau5"),
    lambda y0: node_rl.odeint(HNN(), y0, TIMES),
    lambda y0: node_rl.odeint(HNN(), y0, TIMES, method="rk4", options={"step_size": 0.125}),
    lambda y0: node_rl.odeint(HNN(), y0, TIMES, method="dopri8"),
], ids=["solve-dopri5", "solve-rk4", "solve-radau5", "odeint-dopri5", "odeint-rk4", "odeint-torchdiffeq"])
def test_a_state_outside_the_graph_is_refused_in_one_line(call):
    # With gradients on, such a field differentiates the states themselves: y0 must require grad (as in torchdiffeq).
    with pytest.raises(ValueError, match="y0.requires_grad_") as error:
        call(initial_state().detach())
    assert "torch.autograd.grad" in one_line(error)


@pytest.mark.parametrize("call", [
    lambda y0: node_rl.odeint_adjoint(HNN(), y0, TIMES, method="rk4", options={"step_size": 0.125}),
    lambda y0: node_rl.solve(HNN(), y0, TIMES, "torchdiffeq:dopri5", adjoint="backsolve"),
], ids=["odeint_adjoint-rk4", "solve-torchdiffeq-backsolve"])
def test_torchdiffeqs_own_adjoint_refuses_in_one_line(call):
    # torchdiffeq's forward solve runs under no_grad, and is not ours to change: the alternatives are named.
    with pytest.raises(ValueError, match="solves forward without gradients") as error:
        call(initial_state())
    assert "dopri5" in one_line(error)


def test_a_field_that_enables_gradients_itself_still_runs_torchdiffeqs_adjoint():
    got = values_and_gradients(lambda f, y: node_rl.odeint_adjoint(f, y, TIMES, method="rk4",
                                                                   options={"step_size": 0.125}),
                               SelfEnablingHNN(), initial_state())
    want = values_and_gradients(lambda f, y: torchdiffeq.odeint_adjoint(f, y, TIMES, method="rk4",
                                                                        options={"step_size": 0.125}),
                                SelfEnablingHNN(), initial_state())
    assert_close(got, want, rtol=0, atol=0)


def test_implicit_jacobians_under_inference_mode_are_made():
    # Under inference_mode no graph is recorded, and every Jacobian came out zero: Newton's iteration became a
    # fixed-point one, with many more steps on a stiff problem. They are made outside inference mode.
    matrix = torch.tensor([[-1000.0, 0.0], [0.0, -1.0]], dtype=DTYPE)
    y0 = torch.ones(3, 2, dtype=DTYPE)
    _, stats = node_rl.solve(lambda t, y: y @ matrix.T, y0, TIMES, "radau5", return_stats=True)
    with torch.inference_mode():
        _, stats_inference = node_rl.solve(lambda t, y: y @ matrix.T, y0, TIMES, "radau5", return_stats=True)
    assert stats_inference.steps.tolist() == stats.steps.tolist()


# Events: the time gradient's slope, and the calls torchdiffeq's steps serve.

def _event_solution(field, y0, method):
    """The times at which each row's squared distance from its start reaches 0.0015 (between t = 0.5 and 1 for
    these rows), their gradients (with the held states') for y0 and the field's parameters."""
    start = y0.detach().clone()
    ys, stats = node_rl.solve(field, y0, TIMES, method, return_stats=True,
                              event=Event(lambda t, y: (y - start).pow(2).sum(-1) - 0.0015, direction=1))
    times = stats.event.times
    assert bool(stats.event.fired.all())
    inputs = (y0, *field.parameters())
    grads = torch.autograd.grad(times.sum() + ys[-1].sum(), inputs, allow_unused=True)
    return times.detach(), [torch.zeros_like(x) if g is None else g for g, x in zip(grads, inputs)]


@pytest.mark.parametrize("method", ["dopri5", "rk4", "radau5"])
def test_event_times_and_their_gradients_with_a_field_that_differentiates_inside(method):
    """The event time's gradient takes the field's slope at the event: the bare field gives what the same field
    written to enable gradients itself gives."""
    y0 = torch.tensor([[0.9, 0.1], [0.7, -0.3], [1.1, 0.4]], dtype=DTYPE, requires_grad=True)
    got = _event_solution(HNN(), y0, method)
    want = _event_solution(SelfEnablingHNN(), y0, method)
    torch.testing.assert_close(got[0], want[0], rtol=0, atol=0)
    for grad, grad_want in zip(got[1], want[1], strict=True):
        torch.testing.assert_close(grad, grad_want, rtol=1e-12, atol=1e-14)


def _moved(start: torch.Tensor):
    """An event that fires once the state is 0.1 from ``start`` (every orbit of the field gets there)."""
    start = start.detach().clone()
    return lambda t, y: (y - start).pow(2).sum() - 0.01


def test_odeint_event_takes_torchdiffeqs_values_and_gradients():
    """torchdiffeq's gradient through the event time evaluates the field once with gradients off, so it can
    only run the field written to enable them itself; node_rl runs the bare field, to the same bits."""
    event = _moved(initial_state(rows=1))

    def solved(odeint_event, odeint, field):
        """The event time and state, and their gradients for y0 and the field's parameters."""
        def time_and_state(field, y0):
            t, ys = odeint_event(field, y0, torch.tensor(0.0, dtype=DTYPE), event_fn=event,
                                 odeint_interface=odeint)
            return torch.cat([t.reshape(1), ys[-1].reshape(-1)])
        return values_and_gradients(time_and_state, field, initial_state(rows=1))

    assert_close(solved(node_rl.odeint_event, node_rl.odeint, HNN()),
                 solved(torchdiffeq.odeint_event, torchdiffeq.odeint, SelfEnablingHNN()), rtol=0, atol=0)


def test_odeint_event_under_no_grad_gives_the_values_with_gradients():
    y0 = initial_state(rows=1)
    with_gradients = node_rl.odeint_event(HNN(), y0, torch.tensor(0.0, dtype=DTYPE), event_fn=_moved(y0))
    with torch.no_grad():
        without = node_rl.odeint_event(HNN(), y0, torch.tensor(0.0, dtype=DTYPE), event_fn=_moved(y0))
    for got, want in zip(without, with_gradients, strict=True):
        torch.testing.assert_close(got, want.detach(), rtol=0, atol=0)


def test_a_torchdiffeq_solve_under_no_grad_refuses_in_one_line():
    with torch.no_grad(), pytest.raises(ValueError, match="under torch.no_grad") as error:
        node_rl.solve(HNN(), initial_state(rows=1), TIMES, "torchdiffeq:dopri5")
    assert "torch.autograd.grad" in one_line(error)
