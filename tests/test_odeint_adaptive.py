"""node_rl.odeint's adaptive methods: dopri5 (torchdiffeq's default), bosh3 and tsit5 are served in-house
with torchdiffeq's steps; what the in-house stepper does not serve still goes to torchdiffeq."""

import pytest
import torch
import torchdiffeq

import node_rl
from problems import Counted, van_der_pol_mu2

F64 = torch.float64


def spring(t, state):
    x, v = state
    return v, -4.0 * x - 0.3 * v + torch.sin(t)


field = van_der_pol_mu2


def _served_by(monkeypatch, call) -> str:
    """Which path served ``call()``: "in-house" when torchdiffeq.odeint was never reached."""
    reached = []
    real = torchdiffeq.odeint

    def spy(*args, **kwargs):
        reached.append(True)
        return real(*args, **kwargs)

    monkeypatch.setattr(torchdiffeq, "odeint", spy)
    call()
    monkeypatch.setattr(torchdiffeq, "odeint", real)
    return "torchdiffeq" if reached else "in-house"


Y0 = torch.tensor([[2.0, 0.0], [1.0, 0.5]], dtype=F64)
T = torch.linspace(0, 4, 5, dtype=F64)

SERVED = {
    "dopri5 (the default)": dict(method=None),
    "dopri5": dict(method="dopri5"),
    "bosh3": dict(method="bosh3"),
    "tsit5": dict(method="tsit5"),
    "rk4 on a grid": dict(method="rk4", options={"step_size": 0.1}),
    "dopri5 with torchdiffeq's controller options": dict(method="dopri5", options={
        "first_step": 0.1, "max_step": 0.5, "min_step": 1e-8, "safety": 0.8, "ifactor": 5.0, "dfactor": 0.3,
        "max_num_steps": 1000, "norm": lambda x: x.abs().max(), "dtype": F64}),
}
LEFT_TO_TORCHDIFFEQ = {
    "dopri8": dict(method="dopri8"),
    "step_t": dict(method="dopri5", options={"step_t": torch.tensor([1.5], dtype=F64)}),
    "jump_t": dict(method="dopri5", options={"jump_t": torch.tensor([1.5], dtype=F64)}),
    "a float32 time dtype": dict(method="dopri5", options={"dtype": torch.float32}),
    "tensor tolerances": dict(method="dopri5", rtol=torch.tensor(1e-6), atol=torch.tensor(1e-8)),
    "an unknown option": dict(method="dopri5", options={"nonsense": 1}),
    "safety 1 (never ends)": dict(method="dopri5", options={"safety": 1.0, "max_num_steps": 50}),
}


@pytest.mark.parametrize("kwargs", SERVED.values(), ids=SERVED.keys())
def test_these_calls_are_served_in_house(monkeypatch, kwargs):
    assert _served_by(monkeypatch, lambda: node_rl.odeint(field, Y0, T, **kwargs)) == "in-house"


@pytest.mark.parametrize("kwargs", LEFT_TO_TORCHDIFFEQ.values(), ids=LEFT_TO_TORCHDIFFEQ.keys())
def test_these_calls_go_to_torchdiffeq(monkeypatch, kwargs):
    def call():
        try:
            node_rl.odeint(field, Y0, T, **kwargs)
        except AssertionError:  # torchdiffeq's own failure (safety 1 runs into max_num_steps)
            pass
    assert _served_by(monkeypatch, call) == "torchdiffeq"


def test_a_gradient_through_t_or_an_event_goes_to_torchdiffeq(monkeypatch):
    t = T.clone().requires_grad_(True)
    assert _served_by(monkeypatch, lambda: node_rl.odeint(field, Y0, t)) == "torchdiffeq"
    event = lambda t, y: y[0, 0] + 0.5  # noqa: E731
    assert _served_by(monkeypatch, lambda: node_rl.odeint(field, Y0, T[:2], event_fn=event)) == "torchdiffeq"


@pytest.mark.parametrize("method", ["dopri5", "bosh3"])
@pytest.mark.parametrize("reverse", [False, True], ids=["increasing t", "decreasing t"])
def test_a_tuple_state_takes_torchdiffeq_s_steps_with_its_mixed_norm(method, reverse):
    state = (torch.ones(3, dtype=F64), torch.zeros(3, dtype=F64))
    t = torch.linspace(0, 6, 4, dtype=F64)
    t = t.flip(0) if reverse else t
    ours, theirs = Counted(spring), Counted(spring)
    got = node_rl.odeint(ours, state, t, rtol=1e-6, atol=1e-9, method=method)
    want = torchdiffeq.odeint(theirs, state, t, rtol=1e-6, atol=1e-9, method=method)
    assert isinstance(got, tuple) and ours.calls == theirs.calls
    if method == "dopri5":  # bosh3 interpolates otherwise (test_adaptive_rk.py)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    # With a user norm over the tuple: the first part only.
    ours, theirs = Counted(spring), Counted(spring)
    norm = lambda parts: parts[0].abs().max()  # noqa: E731
    node_rl.odeint(ours, state, t, method=method, options={"norm": norm})
    torchdiffeq.odeint(theirs, state, t, method=method, options={"norm": norm})
    assert ours.calls == theirs.calls


def test_the_default_call_is_torchdiffeq_s_dopri5():
    ours, theirs = Counted(field), Counted(field)
    torch.testing.assert_close(node_rl.odeint(ours, Y0, T), torchdiffeq.odeint(theirs, Y0, T), rtol=1e-10, atol=1e-10)
    assert ours.calls == theirs.calls


def test_backprop_through_odeint_gives_torchdiffeq_s_gradient():
    weight = torch.tensor([[0.0, 1.0], [-1.0, -0.2]], dtype=F64, requires_grad=True)
    fn = lambda t, y: torch.tanh(y @ weight.T)  # noqa: E731
    grads = [torch.autograd.grad(odeint(fn, Y0, T, rtol=1e-8, atol=1e-10).square().sum(), weight)[0]
             for odeint in (node_rl.odeint, torchdiffeq.odeint)]
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-7, atol=1e-9)


def test_a_failed_served_solve_is_an_assertion_error_as_in_torchdiffeq():
    with pytest.raises(AssertionError, match="step budget exhausted") as caught:
        node_rl.odeint(lambda t, y: -y, torch.ones(1), torch.tensor([0.0, 100.0]), options={"max_num_steps": 3})
    assert isinstance(caught.value.__cause__, node_rl.solvers.SolverError)
    with pytest.raises(AssertionError, match="max_num_steps exceeded"):
        torchdiffeq.odeint(lambda t, y: -y, torch.ones(1), torch.tensor([0.0, 100.0]), options={"max_num_steps": 3})


class Spiral(torch.nn.Module):
    """torchdiffeq's ode_demo field: f(y) = MLP(y**3)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(1)
        self.net = torch.nn.Sequential(torch.nn.Linear(2, 50), torch.nn.Tanh(), torch.nn.Linear(50, 2)).double()
        self.calls = 0

    def forward(self, t, y):
        self.calls += 1
        return self.net(y ** 3)


def _adjoint_gradients(odeint_adjoint, module, y0, t, **kwargs):
    module.zero_grad()
    y0 = y0.detach().clone().requires_grad_(True)
    module.calls = 0
    odeint_adjoint(module, y0, t, rtol=1e-7, atol=1e-9, **kwargs).square().sum().backward()
    return torch.cat([y0.grad.reshape(-1)] + [p.grad.reshape(-1) for p in module.parameters()]), module.calls


ADJOINT_CASES = {
    "defaults": {},
    "seminorm": {"adjoint_options": {"norm": "seminorm"}},
    "adjoint tolerances": {"adjoint_rtol": 1e-5, "adjoint_atol": 1e-7},
    "bosh3 backward": {"adjoint_method": "bosh3"},
    "a callable adjoint norm": {"adjoint_options": {"norm": lambda parts: max(p.abs().max() for p in parts)}},
    "bosh3 both ways": {"method": "bosh3"},
}


@pytest.mark.parametrize("kwargs", ADJOINT_CASES.values(), ids=ADJOINT_CASES.keys())
def test_odeint_adjoint_is_served_in_house_with_torchdiffeq_s_gradients(monkeypatch, kwargs):
    module, t = Spiral(), torch.linspace(0, 1.5, 10, dtype=F64)
    y0 = torch.tensor([[2.0, 0.0]], dtype=F64)
    want, their_calls = _adjoint_gradients(torchdiffeq.odeint_adjoint, module, y0, t, **kwargs)
    monkeypatch.setattr(torchdiffeq, "odeint_adjoint", None)  # would fail if reached
    monkeypatch.setattr(torchdiffeq, "odeint", None)
    got, our_calls = _adjoint_gradients(node_rl.odeint_adjoint, module, y0, t, **kwargs)
    assert our_calls == their_calls  # the same steps forward and backward
    if "bosh3" not in (kwargs.get("method"), kwargs.get("adjoint_method")):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)
    else:  # bosh3's outputs inside a step come from a better interpolant: no further from the true gradient
        monkeypatch.undo()
        exact, _ = _adjoint_gradients(torchdiffeq.odeint_adjoint, module, y0, t, method="dopri8", adjoint_rtol=1e-12,
                                      adjoint_atol=1e-12)
        assert float((got - exact).abs().max()) <= float((want - exact).abs().max())


def test_the_seminorm_takes_fewer_backward_steps():
    module, t = Spiral(), torch.linspace(0, 1.5, 10, dtype=F64)
    y0 = torch.tensor([[2.0, 0.0]], dtype=F64)
    _, full = _adjoint_gradients(node_rl.odeint_adjoint, module, y0, t)
    _, semi = _adjoint_gradients(node_rl.odeint_adjoint, module, y0, t, adjoint_options={"norm": "seminorm"})
    assert semi < full


def test_odeint_adjoint_of_a_tuple_state_with_explicit_adjoint_params():
    weight = torch.tensor([[0.0, 1.0], [-1.0, -0.2]], dtype=F64, requires_grad=True)

    def rotate(t, state):
        x, v = state
        return torch.tanh(v @ weight), -x

    state = (torch.ones(2, dtype=F64, requires_grad=True), torch.zeros(2, dtype=F64, requires_grad=True))
    t = torch.linspace(0, 2, 5, dtype=F64)
    grads = []
    for odeint_adjoint in (torchdiffeq.odeint_adjoint, node_rl.odeint_adjoint):
        out = odeint_adjoint(rotate, state, t, adjoint_params=(weight,))
        grads.append(torch.autograd.grad(sum(part.square().sum() for part in out), (*state, weight)))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


def test_odeint_adjoint_leaves_to_torchdiffeq_what_it_does_not_serve(monkeypatch):
    module = Spiral()
    called = []
    real = torchdiffeq.odeint_adjoint
    monkeypatch.setattr(torchdiffeq, "odeint_adjoint", lambda *a, **k: (called.append(k), real(*a, **k))[1])
    y0, t = torch.tensor([[2.0, 0.0]], dtype=F64), torch.linspace(0, 1.5, 4, dtype=F64)
    node_rl.odeint_adjoint(module, y0, t, adjoint_method="rk4", adjoint_options={"step_size": 0.1})
    node_rl.odeint_adjoint(module, y0, t.clone().requires_grad_(True))
    assert len(called) == 2
    with pytest.raises(ValueError, match="func must be an instance of nn.Module"):
        node_rl.odeint_adjoint(lambda t, y: -y, y0, t)
