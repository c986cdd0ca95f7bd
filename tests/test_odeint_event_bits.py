"""node_rl.odeint_event runs torchdiffeq's own steps without its wrappers (solvers/torchdiffeq_api/event.py):
event times, states and gradients must be torchdiffeq's, bit for bit, and what it does not serve must reach
torchdiffeq's odeint_event unchanged."""

import pytest
import torch
import torchdiffeq

import node_rl
from node_rl.bench.bouncing_ball import BouncingBall, bounce

F64 = torch.float64


def same_bits(a, b) -> bool:
    """Equal to the bit (torch.equal would take -0.0 for 0.0), for tensors or nested tuples and lists."""
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(same_bits(x, y) for x, y in zip(a, b))
    return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a.view(torch.int64), b.view(torch.int64))


def both(run):
    """``run(odeint, odeint_event)`` through node_rl and through torchdiffeq."""
    return run(node_rl.odeint, node_rl.odeint_event), run(torchdiffeq.odeint, torchdiffeq.odeint_event)


@pytest.mark.parametrize("interface", ["node_rl", "torchdiffeq"])
def test_the_bouncing_ball_is_torchdiffeqs_to_the_bit(interface):
    ball = BouncingBall()
    odeint = node_rl.odeint if interface == "node_rl" else torchdiffeq.odeint
    ours = bounce(ball, odeint, node_rl.odeint_event)
    theirs = bounce(ball, torchdiffeq.odeint, torchdiffeq.odeint_event)
    times, state, grads = ours
    assert len(times) == 8 and bool((times[1:] > times[:-1]).all())
    assert all(g is not None and bool(g.abs().sum() > 0) for g in grads[:4])  # t0, pos, vel, gravity
    assert same_bits(list(ours), list(theirs))


@pytest.mark.parametrize("method", ["dopri5", "bosh3", "dopri8", "fehlberg2", "adaptive_heun"])
def test_every_adaptive_runge_kutta_method_and_a_time_dependent_field(method):
    """A field that reads t (the stages at the step's end are evaluated just before it), an event that reads t
    and gives two values (torchdiffeq takes their signed minimum), a tuple with a 0-d and a 2-D part."""
    def run(odeint, odeint_event):
        weight = torch.tensor(0.7, dtype=F64, requires_grad=True)
        y0 = (torch.tensor(1.0, dtype=F64, requires_grad=True), torch.full((2, 2), 0.5, dtype=F64))
        t0 = torch.tensor(0.25, dtype=F64, requires_grad=True)

        def field(t, y):
            return -weight * y[0] * torch.cos(t), y[1] * torch.sin(t) - y[0]

        def event_fn(t, y):
            return torch.stack([y[0] - 0.6 - 0.01 * t, 5.0 - y[1].sum()])  # the first crosses near t = 0.8

        event_t, solution = odeint_event(field, y0, t0, event_fn=event_fn, odeint_interface=odeint, method=method,
                                         rtol=1e-5, atol=1e-7)
        loss = event_t * 3 + solution[0][-1] + solution[1][-1].sum() + solution[1][0].sum()
        grads = torch.autograd.grad(loss, (weight, y0[0], t0))
        return event_t.detach(), [s.detach() for s in solution], list(grads)

    ours, theirs = both(run)
    assert same_bits(list(ours), list(theirs))


def test_a_tensor_state_with_options():
    def run(odeint, odeint_event):
        y0 = torch.tensor([2.0, 0.0], dtype=F64, requires_grad=True)
        event_t, solution = odeint_event(lambda t, y: torch.stack([y[1], -y[0]]), y0, torch.tensor([0.0], dtype=F64),
                                         event_fn=lambda t, y: y[0] + 1.0, odeint_interface=odeint,
                                         options={"first_step": 0.01, "max_step": 0.5, "safety": 0.8})
        (grad,) = torch.autograd.grad(event_t.sum() + solution[-1].sum(), y0)
        return [event_t.detach(), solution.detach(), grad]

    ours, theirs = both(run)
    assert same_bits(ours, theirs)


def test_an_event_at_the_start_and_a_step_budget_are_torchdiffeqs():
    def at_start(odeint, odeint_event):
        return odeint_event(lambda t, y: -y, torch.ones(1, dtype=F64), torch.tensor(0.0, dtype=F64),
                            event_fn=lambda t, y: y[0] - 1.0, odeint_interface=odeint)

    ours, theirs = both(at_start)
    assert same_bits(list(ours), list(theirs))

    def never(odeint, odeint_event):
        with pytest.raises(AssertionError) as raised:
            odeint_event(lambda t, y: -y, torch.ones(1, dtype=F64), torch.tensor(0.0, dtype=F64),
                         event_fn=lambda t, y: y[0] + 1.0, odeint_interface=odeint, options={"max_num_steps": 5})
        return str(raised.value)

    ours, theirs = both(never)
    assert ours == theirs and "max_num_steps exceeded" in ours


def _served_here(monkeypatch, call) -> bool:
    """Whether ``call`` runs without torchdiffeq's odeint_event (which is made to fail)."""
    def refuse(*args, **kwargs):
        raise LookupError("torchdiffeq's odeint_event")

    monkeypatch.setattr(torchdiffeq, "odeint_event", refuse)
    try:
        call()
    except LookupError:
        return False
    finally:
        monkeypatch.undo()
    return True


def _call(**changes):
    arguments = dict(func=lambda t, y: -y, y0=torch.ones(1, dtype=F64), t0=torch.tensor(0.0, dtype=F64),
                     event_fn=lambda t, y: y[0] - 0.5)
    arguments.update(changes)
    return lambda: node_rl.odeint_event(**arguments)


def test_what_is_served_here_and_what_torchdiffeq_serves(monkeypatch):
    assert _served_here(monkeypatch, _call())
    assert _served_here(monkeypatch, _call(odeint_interface=torchdiffeq.odeint, method="bosh3"))
    handed_over = [
        _call(reverse_time=True, event_fn=lambda t, y: y[0] - 2.0),
        _call(y0=torch.ones(1)),  # float32
        _call(t0=torch.tensor(0.0)),
        _call(odeint_interface=node_rl.odeint_adjoint),
        _call(method="rk4", options={"step_size": 0.1}),
        _call(options={"dtype": torch.float32}),
        _call(rtol=torch.tensor(1e-6, dtype=F64)),
    ]
    for call in handed_over:
        assert not _served_here(monkeypatch, call)


def test_step_callbacks_go_to_torchdiffeq(monkeypatch):
    class Field(torch.nn.Module):
        def forward(self, t, y):
            return -y

        def callback_step(self, t0, y0, dt):
            pass

    assert not _served_here(monkeypatch, _call(func=Field()))


def test_the_callback_names_are_torchdiffeqs():
    from torchdiffeq._impl.misc import _all_adjoint_callback_names, _all_callback_names

    from node_rl.solvers.torchdiffeq_api.plain_request import CALLBACKS
    assert CALLBACKS == tuple(_all_callback_names) + tuple(_all_adjoint_callback_names)


def test_the_followed_torchdiffeq_is_the_installed_one():
    """The lean path follows torchdiffeq 0.2.5's internals; under another version every call is handed over
    (and this test says that the bench row would then measure torchdiffeq against itself)."""
    from node_rl.solvers.torchdiffeq_api import event
    assert event._torchdiffeq_followed(), torchdiffeq.__version__
