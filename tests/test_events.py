"""solve(..., event=...): per-row events for every method family, against analytic event times.

Two problems with known answers:
- a batch of balls dropped from heights h_r: ``h = 0`` at ``sqrt(2 h_r / g)``;
- exponential decay ``y' = -k y`` reaching ``c``: ``tau = log(y0 / c) / k``, whose
  gradients are ``dtau/dk = -tau / k``, ``dtau/dc = -1 / (c k)``, ``dtau/dy0 = 1 / (y0 k)``.
"""

import math

import pytest
import torch

from node_rl import solve
from node_rl.solvers import Event, info

GRAVITY = 9.81
HEIGHTS = torch.tensor([1.0, 2.0, 0.5, 50.0], dtype=torch.float64)  # the last never lands before t = 2


def falling(t, y):
    return torch.stack([y[..., 1], torch.full_like(y[..., 0], -GRAVITY)], -1)


def dropped():
    return torch.stack([HEIGHTS, torch.zeros_like(HEIGHTS)], -1)


def height(t, y):
    return y[..., 0]


def landing_times():
    return torch.sqrt(2 * HEIGHTS / GRAVITY)


# (method, solve keywords, tolerance on the event time): one of every family.
FAMILIES = [
    ("euler", dict(step_size=1e-3), 1e-3),                    # in-house fixed grid, first order
    ("rk4", dict(step_size=0.05), 1e-9),                      # in-house fixed grid
    ("torchdiffeq:rk4", dict(step_size=0.05), 1e-9),          # torchdiffeq fixed grid
    ("dopri5", {}, 1e-9),                                     # in-house adaptive
    ("tsit5", dict(options={"per_row": True}), 1e-9),         # in-house adaptive, per-row steps
    ("torchdiffeq:dopri5", {}, 1e-9),                         # torchdiffeq adaptive
    ("torchode:dopri5", {}, 1e-9),                            # per-sample adaptive
    ("backward_euler", dict(step_size=1e-3), 1e-3),           # implicit fixed step
    ("radau5", {}, 1e-9),                                     # implicit adaptive, per-row
    ("kvaerno5", {}, 1e-9),                                   # ESDIRK, per-row
    ("scipy:LSODA", {}, 1e-6),                                # scipy
]


@pytest.mark.parametrize("method, kwargs, tol", FAMILIES, ids=[f[0] for f in FAMILIES])
def test_each_row_stops_at_its_own_event(method, kwargs, tol):
    t = torch.linspace(0.0, 2.0, 9, dtype=torch.float64)
    ys, stats = solve(falling, dropped(), t, method, rtol=1e-10, atol=1e-12, return_stats=True,
                      event=Event(height, direction=-1), **kwargs)
    record = stats.event
    assert record.fired.tolist() == [True, True, True, False]
    assert torch.allclose(record.times[:3], landing_times()[:3], atol=tol, rtol=0)
    assert math.isnan(record.times[3])
    assert record.states[:3, 0].abs().max() < 50 * tol  # on the ground, to the method's accuracy
    for row in range(3):  # each landed row is held at its landing state for the later outputs
        after = t > record.times[row]
        assert torch.equal(ys[after, row], record.states[row].expand(int(after.sum()), 2))
        before = ~after
        assert (ys[before, row, 0] > -1e-9).all()
    plain = solve(falling, dropped(), t, method, rtol=1e-10, atol=1e-12, **kwargs)
    if info(method).per_sample:
        # A row that never fires runs to the end exactly as without the event.
        assert torch.allclose(ys[:, 3], plain[:, 3], rtol=1e-9, atol=1e-12)
    else:
        assert torch.allclose(ys[:, 3], plain[:, 3], rtol=1e-6, atol=1e-9)


def oscillator(t, y):
    return torch.stack([y[..., 1], -y[..., 0]], -1)


@pytest.mark.parametrize("method, kwargs", [("dopri5", {}), ("rk4", dict(step_size=0.01)), ("radau5", {})])
def test_direction_picks_the_first_crossing_of_that_sign(method, kwargs):
    # y = cos t: falls through zero at pi/2, rises through it at 3 pi/2.
    y0 = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    t = torch.tensor([0.0, 6.0], dtype=torch.float64)
    expected = {-1: math.pi / 2, 1: 3 * math.pi / 2, 0: math.pi / 2}
    for direction, when in expected.items():
        _, stats = solve(oscillator, y0, t, method, rtol=1e-10, atol=1e-12, return_stats=True,
                         event=Event(height, direction=direction), **kwargs)
        assert abs(float(stats.event.times[0]) - when) < 1e-7, (direction, stats.event.times)


def test_non_terminal_event_reports_and_leaves_the_solution_alone():
    y0 = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    t = torch.linspace(0.0, 10.0, 21, dtype=torch.float64)
    plain = solve(oscillator, y0, t, "dopri5", rtol=1e-9, atol=1e-11)
    ys, stats = solve(oscillator, y0, t, "dopri5", rtol=1e-9, atol=1e-11, return_stats=True,
                      event=Event(height, terminal=False))
    assert torch.allclose(ys, plain, rtol=1e-7, atol=1e-9)
    # cos t crosses zero at pi/2 + k pi: 3 times in [0, 10]; sin t at pi, 2 pi, 3 pi (t = 0 does not count).
    assert stats.event.crossings.tolist() == [3, 3]
    assert torch.allclose(stats.event.times, torch.tensor([math.pi / 2, math.pi], dtype=torch.float64), atol=1e-8)


def test_decreasing_time_and_an_unbatched_state():
    # Backwards from t = 2, y' = -y: y(t) = e^{2 - t} y(2) grows as t falls; reaches 3 at t = 2 - log 3.
    t = torch.tensor([2.0, -1.0], dtype=torch.float64)
    y0 = torch.tensor([1.0], dtype=torch.float64)
    ys, stats = solve(lambda t, y: -y, y0, t, "dopri5", rtol=1e-10, atol=1e-12, return_stats=True,
                      event=lambda t, y: y[0] - 3.0)
    assert stats.event.fired.tolist() == [True]
    assert abs(float(stats.event.times[0]) - (2 - math.log(3))) < 1e-8
    assert abs(float(ys[-1, 0]) - 3.0) < 1e-8  # held at the event


def test_time_dependent_event_function():
    # y' = 1 from 0: y = t meets the moving line 2 - t at t = 1, per row offsets shift it.
    offsets = torch.tensor([0.0, 0.5], dtype=torch.float64)
    y0 = offsets[:, None].clone()
    _, stats = solve(lambda t, y: torch.ones_like(y), y0, torch.tensor([0.0, 3.0], dtype=torch.float64),
                     "rk4", step_size=0.1, return_stats=True,
                     event=lambda t, y: y[:, 0] - (2.0 - torch.as_tensor(t).reshape(-1)))
    assert torch.allclose(stats.event.times, (2.0 - offsets) / 2, atol=1e-12)


def decay_event(k, y0, c, method, adjoint, **kwargs):
    params = (k,) if adjoint == "backsolve" else None
    _, stats = solve(lambda t, y: -k * y, y0, torch.tensor([0.0, 3.0], dtype=torch.float64), method,
                     rtol=1e-10, atol=1e-12, adjoint=adjoint, adjoint_params=params, return_stats=True,
                     event=Event(lambda t, y: y[:, 0] - c, direction=-1), **kwargs)
    return stats.event


# Every adjoint mode of one method per family (radau5's checkpoint mode is left out for time).
GRADIENT_CASES = [(method, adjoint, kwargs) for method, kwargs in
                  (("dopri5", {}), ("rk4", dict(step_size=0.02)), ("torchode:dopri5", {}))
                  for adjoint in info(method).adjoint_modes] + [
    ("radau5", None, {}), ("radau5", "backsolve", {}), ("scipy:BDF", "backsolve", {})]


@pytest.mark.parametrize("method, adjoint, kwargs", GRADIENT_CASES,
                         ids=[f"{m}-{a}" for m, a, _ in GRADIENT_CASES])
def test_event_time_gradients_match_finite_differences(method, adjoint, kwargs):
    k = torch.tensor(1.3, dtype=torch.float64, requires_grad=True)
    y0 = torch.tensor([[2.0], [3.0]], dtype=torch.float64, requires_grad=True)
    c = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    record = decay_event(k, y0, c, method, adjoint, **kwargs)

    def loss(record):
        return record.times.sum() + 0.3 * record.states.sum()

    grads = torch.autograd.grad(loss(record), (k, y0, c))
    eps = 1e-6

    def central(shift):
        with torch.no_grad():
            plus = loss(decay_event(*(a + s for a, s in zip((k, y0, c), shift)), method, None, **kwargs))
            minus = loss(decay_event(*(a - s for a, s in zip((k, y0, c), shift)), method, None, **kwargs))
        return float(plus - minus) / (2 * eps)

    unit = torch.zeros_like(y0)
    unit[1, 0] = eps
    finite = (central((eps, 0 * y0, 0.0)), central((0.0, unit, 0.0)), central((0.0, 0 * y0, eps)))
    computed = (float(grads[0]), float(grads[1][1, 0]), float(grads[2]))
    assert computed == pytest.approx(finite, rel=1e-5, abs=1e-6)
    # And the analytic gradient of the event times alone, through the states' 0.3 c each:
    tau = torch.log(y0.detach()[:, 0] / 0.7) / 1.3
    assert float(grads[0]) == pytest.approx(float((-tau / 1.3).sum()), rel=1e-5)
    assert float(grads[2]) == pytest.approx(-2 / (0.7 * 1.3) + 0.3 * 2, rel=1e-5)


def test_bad_events_are_refused():
    y0 = dropped()
    t = torch.tensor([0.0, 1.0], dtype=torch.float64)
    with pytest.raises(ValueError, match="direction must be -1, 0 or 1"):
        solve(falling, y0, t, "rk4", event=Event(height, direction=2))
    with pytest.raises(TypeError, match="callable g"):
        solve(falling, y0, t, "rk4", event=3.0)
    with pytest.raises(ValueError, match="one value per batch row"):
        solve(falling, y0, t, "rk4", event=lambda t, y: y)
    with pytest.raises(TypeError, match="real numbers"):
        solve(falling, y0, t, "rk4", event=lambda t, y: y[:, 0] > 0)
    with pytest.raises(ValueError, match="scan must be a positive int"):
        solve(falling, y0, t, "dopri5", event=Event(height, scan=0))
    with pytest.raises(ValueError, match="grid_constructor"):
        solve(falling, y0, t, "torchdiffeq:rk4", options={"grid_constructor": lambda f, y, t: t}, event=height)
    with pytest.raises(ValueError, match="t.detach"):
        solve(falling, y0, t.clone().requires_grad_(True), "dopri5", event=height)


def test_the_guides_event_examples_run_and_hold():
    """docs/solvers.md's bouncing ball and threshold batch: each asserts its figures itself."""
    from pathlib import Path
    import re
    guide = (Path(__file__).resolve().parents[1] / "docs" / "solvers.md").read_text()
    section = guide.split("## Events", 1)[1].split("\n## ", 1)[0]
    examples = [block for block in re.findall(r"```python\n(.*?)```", section, re.S) if "solve(" in block]
    assert len(examples) == 2
    for example in examples:
        exec(compile(example, "docs/solvers.md", "exec"), {})
