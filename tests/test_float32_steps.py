"""float32 steps (issue 39, item 2): the step-size controller rounds as torchdiffeq's does.

In float32 at tight tolerances the error estimate is mostly rounding, so a controller that rounds
otherwise (float64 arithmetic on a float32 ratio, another RMS reduction) takes other steps. These
tests pin the controller (``explicit/step_control``) to torchdiffeq's bits: run inside torchdiffeq's
own loop, in place of torchdiffeq's functions, it must not change a single evaluation time; and in
``node_rl.odeint`` the first step (its probe and its stages) must be torchdiffeq's to the bit. Whole
in-house solves also need the stages and the error estimate rounded as torchdiffeq rounds them
(a sum over the stacked stages, in torch's reduction order): the test marked xfail says so, and
fails as soon as they are.
"""

import pytest
import torch
import torchdiffeq
from torchdiffeq._impl import misc, rk_common

import node_rl
from node_rl.solvers.explicit.step_control import StepControl

RTOLS = (1e-5, 1e-7, 1e-9)  # atol = rtol / 100, as ode_demo's defaults (1e-7, 1e-9)
STAGES = {"dopri5": 7, "bosh3": 4}  # the evaluations of one attempted step, its first stage included

torch.manual_seed(0)
_NET = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
_SPIRAL_A = torch.tensor([[-0.1, 2.0], [-2.0, -0.1]])


def spiral(t, y):
    """ode_demo's true dynamics."""
    return (y ** 3) @ _SPIRAL_A


def neural(t, y):
    """A small random MLP field, forced in time so that the times' bits reach the values."""
    return _NET(y) + torch.sin(3 * t)


def van_der_pol(t, y):
    """Van der Pol at mu = 0.5, a batch of rows ``(x, v)``."""
    return torch.stack([y[..., 1], 0.5 * (1 - y[..., 0] ** 2) * y[..., 1] - y[..., 0]], -1)


FIELDS = {
    "spiral": (spiral, torch.tensor([[2.0, 0.0]]), 0.6),
    "neural": (neural, torch.randn(4, 2), 2.0),
    "van der pol": (van_der_pol, torch.tensor([[2.0, 0.0], [1.0, 0.5]]), 2.0),
}
# bosh3 at 1e-9 in float32 takes some ten thousand steps for nothing (third order, below rounding): left out.
CASES = [(method, rtol) for method in STAGES for rtol in RTOLS if (method, rtol) != ("bosh3", 1e-9)]


class Recorded:
    """``func`` that records the time of every evaluation, as the float it holds."""

    def __init__(self, func):
        self.func, self.times = func, []

    def __call__(self, t, y):
        self.times.append(t.item())
        return self.func(t, y)


def _ours(norm):
    """torchdiffeq's default norm is ours when none is given."""
    return None if norm is misc._rms_norm else norm


def _error_ratio(error, rtol, atol, y0, y1, norm):
    control = StepControl(rtol=float(rtol), atol=float(atol), norm=_ours(norm))
    return torch.tensor(control.error_ratio(error.clone(), y0, y1), dtype=torch.float64)


def _optimal_step_size(last_step, error_ratio, safety, ifactor, dfactor, order):
    control = StepControl(rtol=0.0, atol=1.0, safety=float(safety), ifactor=float(ifactor), dfactor=float(dfactor))
    return torch.tensor(control.next_step(float(last_step), float(error_ratio), order), dtype=last_step.dtype)


# Each field with torchdiffeq's default RMS norm, and one with a user's norm.
NORMED = {**{name: (field, None) for name, field in FIELDS.items()},
          "neural, a max norm": (FIELDS["neural"], {"norm": lambda x: x.abs().max()})}


@pytest.mark.parametrize("reverse", [False, True], ids=["increasing t", "decreasing t"])
@pytest.mark.parametrize("method, rtol", CASES, ids=[f"{m}-{r:g}" for m, r in CASES])
@pytest.mark.parametrize("field, options", NORMED.values(), ids=NORMED.keys())
def test_in_torchdiffeq_s_loop_our_error_ratio_and_next_step_change_no_evaluation(monkeypatch, field, options, method,
                                                                                   rtol, reverse):
    func, y0, t1 = field
    t = torch.linspace(0, t1, 5)
    t = t.flip(0) if reverse else t
    theirs = Recorded(func)
    with torch.no_grad():
        want = torchdiffeq.odeint(theirs, y0, t, rtol=rtol, atol=rtol / 100, method=method, options=options)
        monkeypatch.setattr(rk_common, "_compute_error_ratio", _error_ratio)
        monkeypatch.setattr(rk_common, "_optimal_step_size", _optimal_step_size)
        ours = Recorded(func)
        got = torchdiffeq.odeint(ours, y0, t, rtol=rtol, atol=rtol / 100, method=method, options=options)
    assert ours.times == theirs.times  # every evaluation, at the same float32 time
    assert torch.equal(got, want)


T0S = {"t0 = 0": 0.0, "t0 = 0.1 (float64 t, no float32 value)": 0.1}


@pytest.mark.parametrize("t0", T0S.values(), ids=T0S.keys())
@pytest.mark.parametrize("reverse", [False, True], ids=["increasing t", "decreasing t"])
@pytest.mark.parametrize("method, rtol", [(m, r) for m in STAGES for r in (1e-3,) + RTOLS],
                         ids=[f"{m}-{r:g}" for m in STAGES for r in (1e-3,) + RTOLS])
@pytest.mark.parametrize("field", FIELDS.values(), ids=FIELDS.keys())
def test_node_rl_odeint_s_first_step_is_torchdiffeq_s_to_the_bit(field, method, rtol, reverse, t0):
    """The initial step (Hairer's, in float32 with its probe at ``t0 + h0`` summed in float64) and the
    first attempted step's stage times: the first evaluations of the solve."""
    func, y0, _ = field
    t = torch.tensor([t0, t0 - 0.05 if reverse else t0 + 0.05], dtype=torch.float64)
    theirs, ours = Recorded(func), Recorded(func)
    with torch.no_grad():
        torchdiffeq.odeint(theirs, y0, t, rtol=rtol, atol=rtol / 100, method=method)
        node_rl.odeint(ours, y0, t, rtol=rtol, atol=rtol / 100, method=method)
    first = 1 + STAGES[method]  # f(t0), the probe, then the stages after the first
    assert len(theirs.times) >= first
    assert ours.times[:first] == theirs.times[:first]


@pytest.mark.xfail(strict=True, reason="issue 39: the in-house stages and error estimate round otherwise than "
                   "torchdiffeq's sum over its stacked stages (adaptive_rk), and in float32 that moves the steps")
def test_whole_float32_solves_make_torchdiffeq_s_evaluations_at_its_times():
    for func, y0, t1 in FIELDS.values():
        t = torch.linspace(0, t1, 5)
        for rtol in RTOLS:
            theirs, ours = Recorded(func), Recorded(func)
            with torch.no_grad():
                want = torchdiffeq.odeint(theirs, y0, t, rtol=rtol, atol=rtol / 100)
                got = node_rl.odeint(ours, y0, t, rtol=rtol, atol=rtol / 100)
            assert ours.times == theirs.times
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


class Hamiltonian(torch.nn.Module):
    """An HNN's field: the symplectic gradient of a learned energy, which differentiates inside."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(3)
        self.net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
        self.reached = []  # per evaluation: whether a backward pass through the solution reached its output

    def forward(self, t, y):
        dH = torch.autograd.grad(self.net(y).sum(), y, create_graph=True)[0]
        slope = torch.stack([dH[:, 1], -dH[:, 0]], 1)
        index = len(self.reached)
        self.reached.append(False)
        slope.register_hook(lambda grad: self.reached.__setitem__(index, True))
        return slope


def test_the_first_step_probe_evaluates_a_field_that_differentiates_inside():
    """torchdiffeq evaluates its probe with gradients on (the caller's mode), at a state in y0's graph;
    so does ours, and keeps none of the probe's graph."""
    torch.manual_seed(4)
    y0 = torch.randn(8, 2, requires_grad=True)
    t = torch.linspace(0, 1, 4)
    field = Hamiltonian()
    got = node_rl.odeint(field, y0, t)
    ours = torch.autograd.grad(got.sum(), y0)[0]
    assert not field.reached[1] and field.reached[2]  # the probe (call 2) is outside the solution's graph
    want = torchdiffeq.odeint(field, y0, t)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ours, torch.autograd.grad(want.sum(), y0)[0], rtol=1e-4, atol=1e-4)
