"""float32 steps (issue 39, item 2): the in-house adaptive pairs round as torchdiffeq's do.

In float32 at tight tolerances the error estimate is mostly rounding, so a stepper that rounds
otherwise takes other steps. These tests pin it to torchdiffeq's bits: the controller
(``explicit/step_control``), run inside torchdiffeq's own loop in place of torchdiffeq's functions,
changes no evaluation time; the first step (its probe and its stages) is torchdiffeq's; and whole
solves, whose stage sums, error estimate and dopri5 interpolant are formed with torchdiffeq's
rounding (``explicit/stage_sums``), make torchdiffeq's evaluations at its times, on its states, and
return its values. So does ``node_rl.odeint_adjoint``'s backward solve, whose norm reduces as
torchdiffeq's and whose augmented state carries the time's adjoint as torchdiffeq's does.
"""

import pytest
import torch
import torchdiffeq
from torchdiffeq._impl import misc, rk_common
from torchdiffeq._impl.bosh3 import _BOGACKI_SHAMPINE_TABLEAU, _BS_C_MID
from torchdiffeq._impl.dopri5 import _DORMAND_PRINCE_SHAMPINE_TABLEAU, DPS_C_MID

import node_rl
from node_rl.solvers.explicit.adaptive_rk import AdaptiveRK
from node_rl.solvers.explicit.embedded_tableaux import BOSH3, DOPRI5, TSIT5
from node_rl.solvers.explicit.stage_sums import (CHAINED_FROM, ChainedSums, FusedSums, TorchdiffeqSums, sum_order,
                                                 torchdiffeq_sums)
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
    """``func`` that records the time of every evaluation, as the float it holds (and, with ``states``, the
    state it is given)."""

    def __init__(self, func, states: bool = False):
        self.func, self.times, self.states = func, [], [] if states else None

    def __call__(self, t, y):
        self.times.append(t.item())
        if self.states is not None:
            self.states.append(y.detach().clone())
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


WHOLE = [(method, rtol) for method in ("dopri5", "bosh3", "tsit5") for rtol in RTOLS]


@pytest.mark.parametrize("reverse", [False, True], ids=["increasing t", "decreasing t"])
@pytest.mark.parametrize("method, rtol", WHOLE, ids=[f"{m}-{r:g}" for m, r in WHOLE])
@pytest.mark.parametrize("field", FIELDS.values(), ids=FIELDS.keys())
def test_whole_float32_solves_make_torchdiffeq_s_evaluations_at_its_times(field, method, rtol, reverse):
    """Every evaluation at torchdiffeq's time, on torchdiffeq's state, to the bit (so every step is its), and
    dopri5's outputs torchdiffeq's to the bit (its quartic fitted and evaluated as torchdiffeq's). bosh3's
    outputs between steps are the cubic Hermite's, by design (test_adaptive_rk.py: more accurate than
    torchdiffeq's quartic); the states it steps through are torchdiffeq's."""
    if method == "tsit5":
        pytest.skip("torchdiffeq 0.2.5 has no tsit5 to compare with")
    func, y0, t1 = field
    t = torch.linspace(0, -t1 if reverse else t1, 5)
    theirs, ours = Recorded(func, states=True), Recorded(func, states=True)
    with torch.no_grad():
        want = torchdiffeq.odeint(theirs, y0, t, rtol=rtol, atol=rtol / 100, method=method)
        got = node_rl.odeint(ours, y0, t, rtol=rtol, atol=rtol / 100, method=method)
    assert ours.times == theirs.times  # the same number of evaluations, each at the same float32 time
    assert all(torch.equal(a, b) for a, b in zip(ours.states, theirs.states))
    if method == "dopri5":
        assert torch.equal(got, want)


@pytest.mark.parametrize("method", ["dopri5", "bosh3"])
def test_a_large_float32_state_takes_the_chained_sums_and_torchdiffeq_s_steps(method):
    """A state of CHAINED_FROM entries or more is summed by the chained adds (the form ``test_whole_...``'s small
    states do not reach): the same evaluations at the same times on the same states."""
    y0 = torch.randn(CHAINED_FROM // 2, 2, generator=torch.Generator().manual_seed(5))
    t = torch.linspace(0, 1.0, 3)
    theirs, ours = Recorded(neural, states=True), Recorded(neural, states=True)
    with torch.no_grad():
        want = torchdiffeq.odeint(theirs, y0, t, rtol=1e-7, atol=1e-9, method=method)
        got = node_rl.odeint(ours, y0, t, rtol=1e-7, atol=1e-9, method=method)
    assert ours.times == theirs.times
    assert all(torch.equal(a, b) for a, b in zip(ours.states, theirs.states))
    if method == "dopri5":
        assert torch.equal(got, want)


@pytest.mark.parametrize("name", ["dopri5", "bosh3"])
def test_the_pairs_weights_are_torchdiffeq_s_float64_values(name):
    """The error weights are torchdiffeq's float64 differences (``35 / 384 - 1951 / 21600``), not the rounded
    exact fractions, which can differ in the last bit; the stage, node and midpoint weights equal its too."""
    pair, tableau, mid = {"dopri5": (DOPRI5, _DORMAND_PRINCE_SHAMPINE_TABLEAU, DPS_C_MID),
                          "bosh3": (BOSH3, _BOGACKI_SHAMPINE_TABLEAU, _BS_C_MID)}[name]
    f64 = torch.float64
    assert torch.equal(torch.tensor([float(c) for c in pair.tableau.c[1:]], dtype=f64), tableau.alpha)
    for row, beta in zip(pair.tableau.a[1:], tableau.beta):
        assert torch.equal(torch.tensor([float(w) for w in row], dtype=f64), beta)
    assert torch.equal(torch.tensor(pair.error, dtype=f64), tableau.c_error)
    if pair.midpoint is not None:  # bosh3 interpolates with the cubic Hermite instead
        assert torch.equal(torch.tensor([float(m) for m in pair.midpoint], dtype=f64), mid)


def _wide_stages(count, dtype, generator):
    """Stages of wide range and both signs, where another order of the same additions rounds otherwise."""
    return [(torch.randn(64, 3, generator=generator, dtype=torch.float64)
             * 2.0 ** torch.randint(-12, 12, (64, 3), generator=generator)).to(dtype) for _ in range(count)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("pair", [DOPRI5, BOSH3, TSIT5], ids=["dopri5", "bosh3", "tsit5"])
def test_the_chained_sums_are_torchdiffeq_s_sums_to_the_bit(pair, dtype):
    """``ChainedSums`` (elementwise products and adds in ``torch.sum``'s order, found on this machine) against
    ``TorchdiffeqSums`` (torchdiffeq's ``torch.sum(K[..., :m] * (w * dt), dim=-1)`` over the stacked stages), for
    every row of each pair's weights, several step sizes of both signs."""
    rows = AdaptiveRK(pair)._rows
    orders = {len(row): sum_order(dtype, len(row)) for row in rows}
    assert all(order is not None for order in orders.values()), orders  # else the stepper takes TorchdiffeqSums
    chained, stacked = ChainedSums(rows, dtype, orders), TorchdiffeqSums(rows, dtype, torch.device("cpu"))
    generator = torch.Generator().manual_seed(1)
    for h in (0.1, -0.0371, 3.3e-4):
        k = _wide_stages(pair.stages, dtype, generator)
        y = _wide_stages(1, dtype, generator)[0]
        ours, theirs = chained.weights(h), stacked.weights(h)
        for row in range(len(rows)):
            assert torch.equal(chained.total(k, row, ours), stacked.total(k, row, theirs)), row
            assert torch.equal(chained.stage(y, k, row, ours), stacked.stage(y, k, row, theirs)), row


def test_the_drop_in_s_float32_takes_torchdiffeq_s_sums_and_float64_the_fused_adds():
    """The chained adds for a large state on the CPU, the stacked expression for a small one and on a GPU."""
    stepper = AdaptiveRK(DOPRI5, torchdiffeq_rounding=True)
    cpu = torch.device("cpu")
    assert isinstance(stepper.stage_sums(torch.float32, cpu, CHAINED_FROM), ChainedSums)
    assert isinstance(stepper.stage_sums(torch.float32, cpu, CHAINED_FROM - 1), TorchdiffeqSums)
    assert isinstance(torchdiffeq_sums(stepper._rows, torch.float32, torch.device("meta"), 10**6), TorchdiffeqSums)
    assert not stepper.stage_sums(torch.float64, cpu, CHAINED_FROM).torchdiffeq_bits


def test_solve_keeps_the_fused_adds_in_float32():
    """``node_rl.solve`` is the library's own API: its float32 sums are the fused adds (half the operations), so
    at tight tolerances its float32 times may be other than torchdiffeq's; its values agree to the tolerance."""
    assert isinstance(AdaptiveRK(DOPRI5).stage_sums(torch.float32, torch.device("cpu"), 2), FusedSums)
    func, y0, t1 = FIELDS["spiral"]
    t = torch.linspace(0, t1, 5)
    with torch.no_grad():
        want = torchdiffeq.odeint(func, y0, t, rtol=1e-7, atol=1e-9)
        got = node_rl.solve(func, y0, t, "dopri5", rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


class Net(torch.nn.Module):
    """A small MLP field, optionally forced in time (whose adjoint then has a time component)."""

    def __init__(self, timed: bool, dtype=torch.float32):
        super().__init__()
        torch.manual_seed(1)
        self.net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2)).to(dtype)
        self.timed, self.times, self.states = timed, [], []

    def forward(self, t, y):
        self.times.append(t.item())
        self.states.append(y.detach().clone())
        out = self.net(y)
        return out + torch.sin(3 * t) if self.timed else out


def _adjoint_run(odeint_adjoint, timed, rtol, dtype=torch.float32, **kwargs):
    """Every evaluation's time and state, forward then backward, the outputs and the gradients."""
    field = Net(timed, dtype)
    y0 = torch.tensor([[1.0, 0.5], [-0.3, 0.8]], dtype=dtype, requires_grad=True)
    ys = odeint_adjoint(field, y0, torch.linspace(0, 2, 4, dtype=dtype), rtol=rtol, atol=rtol / 100, **kwargs)
    ys.square().sum().backward()
    grads = torch.cat([y0.grad.reshape(-1)] + [p.grad.reshape(-1) for p in field.parameters()])
    return field.times, field.states, ys.detach(), grads


ADJOINT_NORMS = {"default norm": {}, "seminorm": {"adjoint_options": {"norm": "seminorm"}}}


@pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad=True to a scalar")
@pytest.mark.parametrize("options", ADJOINT_NORMS.values(), ids=ADJOINT_NORMS.keys())
@pytest.mark.parametrize("rtol", RTOLS[:2])
@pytest.mark.parametrize("timed", [False, True], ids=["autonomous", "time-dependent"])
def test_float32_odeint_adjoint_makes_torchdiffeq_s_evaluations_and_gradients(timed, rtol, options):
    """Forward and backward, every evaluation at torchdiffeq's time on its state, and its gradients, to the bit.
    The backward norm reduces as torchdiffeq's; for a time-dependent field its backward steps are also sized by
    the time's adjoint, which torchdiffeq integrates even with no gradient wanted for t (the time it hands
    the field requires one), and so does ours."""
    want = _adjoint_run(torchdiffeq.odeint_adjoint, timed, rtol, **options)
    got = _adjoint_run(node_rl.odeint_adjoint, timed, rtol, **options)
    assert got[0] == want[0]
    assert all(torch.equal(a, b) for a, b in zip(got[1], want[1]))
    assert torch.equal(got[2], want[2]) and torch.equal(got[3], want[3])


@pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad=True to a scalar")
def test_float64_odeint_adjoint_of_a_time_dependent_field_takes_torchdiffeq_s_backward_steps():
    """In float64 the rounding is the fused adds' (``AdaptiveRK.stage_sums``), so the times are torchdiffeq's
    only to some 1e-11; the evaluations, the time's adjoint included, are its, and so the gradients agree to
    rounding (without the time's adjoint they differed by some 1e-4 at rtol 1e-3)."""
    for rtol in (1e-3, 1e-6):
        want = _adjoint_run(torchdiffeq.odeint_adjoint, True, rtol, torch.float64)
        got = _adjoint_run(node_rl.odeint_adjoint, True, rtol, torch.float64)
        assert len(got[0]) == len(want[0])
        assert max(abs(a - b) for a, b in zip(got[0], want[0])) < 1e-9
        torch.testing.assert_close(got[3], want[3], rtol=1e-10, atol=1e-10)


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
