"""node_rl.odeint / odeint_adjoint / odeint_event: torchdiffeq 0.2.5's API, checked against torchdiffeq itself.

torchdiffeq's own suite runs against these in test_torchdiffeq_peer_suite.py (marker
``peer``); here: the signatures, which calls the in-house stepper serves, and that both
paths give torchdiffeq's results and errors.
"""

import inspect
import math

import pytest
import torch
import torchdiffeq

import node_rl
from node_rl.solvers.torchdiffeq_api import grid as torchdiffeq_grid

FIXED = ("euler", "midpoint", "rk4", "heun2", "heun3")


def _unannotated(function) -> inspect.Signature:
    """The signature's names, kinds and defaults: ours carry type annotations, torchdiffeq's none."""
    signature = inspect.signature(function)
    return signature.replace(parameters=[parameter.replace(annotation=parameter.empty)
                                         for parameter in signature.parameters.values()],
                             return_annotation=signature.empty)


def test_signatures_are_torchdiffeqs():
    assert _unannotated(node_rl.odeint) == inspect.signature(torchdiffeq.odeint)
    assert _unannotated(node_rl.odeint_adjoint) == inspect.signature(torchdiffeq.odeint_adjoint)
    ours, theirs = _unannotated(node_rl.odeint_event), inspect.signature(torchdiffeq.odeint_event)
    assert list(ours.parameters) == list(theirs.parameters)
    assert [parameter.kind for parameter in ours.parameters.values()] == [
        parameter.kind for parameter in theirs.parameters.values()]
    assert ours.parameters["odeint_interface"].default is node_rl.odeint  # theirs defaults to their odeint


def field(t, y):
    return torch.sin(3 * t) * y.flip(-1) - 0.5 * y


GRIDS = [None, {"step_size": 0.07}, {"step_size": 0.25},
         {"grid_constructor": lambda f, y0, t: torch.linspace(float(t[0]), float(t[-1]), 13, dtype=t.dtype)}]


@pytest.mark.parametrize("method", FIXED)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.complex128])
def test_fixed_grid_results_are_torchdiffeqs_and_served_in_house(method, dtype, monkeypatch):
    real = torch.float32 if dtype == torch.float32 else torch.float64
    y0 = torch.tensor([[1.0, -0.5, 2.0], [0.3, 0.2, 0.1]], dtype=dtype)
    cases = [(t, options) for t in (torch.linspace(0, 1, 6, dtype=real), torch.tensor([1.0, 0.2, -0.9], dtype=real))
             for options in GRIDS]
    expected = [torchdiffeq.odeint(field, y0, t, method=method, options=options) for t, options in cases]

    def refuse(*args, **kwargs):
        raise AssertionError("this call should have been served in-house")

    monkeypatch.setattr(torchdiffeq, "odeint", refuse)
    tolerance = 1e-5 if dtype == torch.float32 else 1e-13
    for (t, options), theirs in zip(cases, expected):
        for _ in range(2):  # the second call comes from the kept schedule
            ours = node_rl.odeint(field, y0, t, method=method, options=options)
            assert ours.shape == theirs.shape and ours.dtype == theirs.dtype
            assert torch.allclose(ours, theirs, rtol=tolerance, atol=tolerance), (t, options)


def test_rk4_is_the_three_eighths_rule_not_classical():
    y0 = torch.tensor([1.0], dtype=torch.float64)
    t = torch.tensor([0.0, 1.0], dtype=torch.float64)
    ours = node_rl.odeint(lambda t, y: t ** 3 * y, y0, t, method="rk4")
    classical = node_rl.solve(lambda t, y: t ** 3 * y, y0, t, "rk4")
    three_eighths = node_rl.solve(lambda t, y: t ** 3 * y, y0, t, "torchdiffeq:rk4")
    assert torch.allclose(ours, three_eighths, rtol=1e-14, atol=0)
    assert not torch.allclose(ours, classical, rtol=1e-6, atol=0)


def test_tuple_states_come_back_as_tuples():
    def rotate(t, state):
        x, v = state
        return v, -x

    state = (torch.tensor([1.0, 0.0], dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64))
    t = torch.linspace(0, 2, 5, dtype=torch.float64)
    for method, options in (("rk4", {"step_size": 0.01}), ("dopri5", None)):
        ours = node_rl.odeint(rotate, state, t, method=method, options=options)
        theirs = torchdiffeq.odeint(rotate, state, t, method=method, options=options)
        assert isinstance(ours, tuple) and len(ours) == 2
        for a, b in zip(ours, theirs):
            assert a.shape == b.shape and torch.allclose(a, b, rtol=1e-12, atol=1e-14)


def test_gradients_through_the_in_house_path_match_torchdiffeqs():
    weight = torch.tensor([[0.2, -1.0], [1.0, -0.1]], dtype=torch.float64, requires_grad=True)
    y0 = torch.tensor([1.0, 0.5], dtype=torch.float64, requires_grad=True)
    t = torch.linspace(0, 1, 4, dtype=torch.float64)
    grads = []
    for odeint in (node_rl.odeint, torchdiffeq.odeint):
        ys = odeint(lambda t, y: torch.tanh(weight @ y), y0, t, method="rk4", options={"step_size": 0.1})
        grads.append(torch.autograd.grad(ys.square().sum(), (weight, y0)))
    for ours, theirs in zip(*grads):
        assert torch.allclose(ours, theirs, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("kwargs", [
    dict(method="rk4", options={"step_size": 0.1, "perturb": True}),
    dict(method="midpoint", options={"step_size": 0.1, "interp": "cubic"}),
    dict(method="dopri8"),
    dict(method="adaptive_heun", rtol=1e-6, atol=1e-8),
    dict(method="dopri5", options={"jump_t": torch.tensor([0.5], dtype=torch.float64)}),
])
def test_other_calls_go_to_torchdiffeq_unchanged(kwargs):
    y0 = torch.tensor([1.0, 2.0], dtype=torch.float64)
    t = torch.linspace(0, 1, 7, dtype=torch.float64)
    assert torch.equal(node_rl.odeint(field, y0, t, **kwargs), torchdiffeq.odeint(field, y0, t, **kwargs))
    assert torchdiffeq_grid.plan(field, y0, t, kwargs["method"], kwargs.get("options"), None) is None


def test_callbacks_and_time_gradients_are_left_to_torchdiffeq():
    class WithCallback(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.steps = 0

        def forward(self, t, y):
            return -y

        def callback_step(self, t0, y0, dt):
            self.steps += 1

    func = WithCallback()
    y0 = torch.tensor([1.0])
    node_rl.odeint(func, y0, torch.linspace(0, 1, 5), method="euler")
    assert func.steps == 4  # torchdiffeq calls it once per step
    t = torch.tensor([0.0, 1.0], requires_grad=True)
    (dt,) = torch.autograd.grad(node_rl.odeint(lambda t, y: -y, y0, t, method="euler")[-1].sum(), t)
    assert dt.abs().sum() > 0


def test_bad_input_gets_torchdiffeqs_own_errors():
    y0 = torch.tensor([1.0])
    for odeint in (node_rl.odeint, torchdiffeq.odeint):
        with pytest.raises(AssertionError, match="strictly increasing or decreasing"):
            odeint(lambda t, y: -y, y0, torch.tensor([0.0, 1.0, 0.5]), method="rk4")
        with pytest.raises(ValueError, match="Invalid method"):
            odeint(lambda t, y: -y, y0, torch.tensor([0.0, 1.0]), method="rk5")
        with pytest.raises(ValueError, match="mutually exclusive"):
            odeint(lambda t, y: -y, y0, torch.tensor([0.0, 1.0]), method="rk4",
                   options={"step_size": 0.1, "grid_constructor": lambda f, y, t: t})


def test_adjoint_and_event_go_through_torchdiffeq():
    # odeint_adjoint with a method the in-house stepper lacks (dopri8); the in-house ones: test_odeint_adaptive.py
    y0 = torch.tensor([2.0], dtype=torch.float64, requires_grad=True)
    decay = torch.nn.Linear(1, 1, bias=False).double()
    with torch.no_grad():
        decay.weight.fill_(-1.0)
    func = lambda t, y: decay(y)  # noqa: E731
    t = torch.tensor([0.0, 1.0], dtype=torch.float64)
    ours = node_rl.odeint_adjoint(func, y0, t, adjoint_params=tuple(decay.parameters()), rtol=1e-9, atol=1e-11,
                                  method="dopri8")
    theirs = torchdiffeq.odeint_adjoint(func, y0, t, adjoint_params=tuple(decay.parameters()), rtol=1e-9, atol=1e-11,
                                        method="dopri8")
    assert torch.equal(ours, theirs)
    events = [odeint_event(func, y0, torch.tensor(0.0, dtype=torch.float64), event_fn=lambda t, y: y[0] - 1.0,
                           method="rk4", options={"step_size": 0.01}, atol=1e-10)
              for odeint_event in (node_rl.odeint_event, torchdiffeq.odeint_event)]
    assert torch.equal(events[0][0], events[1][0]) and torch.equal(events[0][1], events[1][1])
    event_t = events[0][0]
    # tau = log(y0), to torchdiffeq's linear interpolation inside the step; d tau / d y0 = 1 / y0.
    assert abs(event_t.item() - math.log(2.0)) < 1e-4
    (grad,) = torch.autograd.grad(event_t, y0)
    assert abs(float(grad) - 0.5) < 1e-3


def test_the_name_torchdiffeq_may_be_bound_to_node_rl_before_its_names_load():
    """The drop-in switch as torchdiffeq's own suite makes it: ``sys.modules["torchdiffeq"] = node_rl`` right
    after ``import node_rl``, which loads odeint and the solvers only on first use. The calls handed to
    torchdiffeq itself (adjoints, events, other methods) must reach torchdiffeq, not node_rl again."""
    import subprocess
    import sys
    script = (
        "import sys, torch, node_rl, torchdiffeq\n"
        "sys.modules['torchdiffeq'] = node_rl\n"
        "import torchdiffeq as td\n"
        "f = lambda t, y: -y\n"
        "y0, t = torch.ones(2), torch.tensor([0.0, 1.0])\n"
        "ys = [td.odeint(f, y0, t, method='dopri8'), td.odeint(f, y0, t, method='euler', options={'step_size': 0.5}),\n"
        "      node_rl.solve(f, y0, t, 'torchdiffeq:dopri5')]\n"
        "print(max(abs(y[-1, 0].item() - 0.36787944) for y in ys[::2]))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert float(done.stdout) < 1e-6  # exp(-1), by torchdiffeq's dopri8 and torchdiffeq:dopri5
