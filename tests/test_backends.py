"""The torchdiffeq backend returns exactly what torchdiffeq returns; torchode steps each row on its own."""

import math

import pytest
import torch
import torchdiffeq
import torchode
from torchdiffeq._impl.odeint import SOLVERS

import node_rl
from node_rl import solvers


def _field(t, y):
    return torch.stack([y[..., 1], -y[..., 0] + torch.sin(t) * y[..., 1]], dim=-1)


def _torchdiffeq_options(name):
    if name == "scipy_solver":
        return {"solver": "RK45"}
    if solvers.info(f"torchdiffeq:{name}").adaptive:
        return None
    return {"step_size": 0.05}


@pytest.mark.parametrize("decreasing", [False, True])
@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_torchdiffeq_methods_equal_odeint_exactly(name, decreasing):
    y0 = torch.tensor([[1.0, 0.0], [0.5, -0.5]], dtype=torch.float64)
    t = torch.linspace(0.0, 2.0, 6, dtype=torch.float64)
    if decreasing:
        t = t.flip(0)
    options = _torchdiffeq_options(name)
    want = torchdiffeq.odeint(_field, y0, t, method=name, rtol=1e-6, atol=1e-8, options=options)
    step_size = options.pop("step_size") if options and "step_size" in options else None
    got = node_rl.solve(_field, y0, t, f"torchdiffeq:{name}", rtol=1e-6, atol=1e-8, step_size=step_size,
                        options=options)
    assert torch.equal(got, want)


@pytest.mark.parametrize("name", ["dopri8", "fehlberg2", "adaptive_heun"])
def test_plain_names_are_the_torchdiffeq_methods(name):
    # dopri5 and bosh3 are in-house (test_adaptive_rk.py compares them with torchdiffeq's).
    y0 = torch.tensor([1.0, 0.0])
    t = torch.linspace(0.0, 1.0, 3)
    assert torch.equal(node_rl.solve(_field, y0, t, name), torchdiffeq.odeint(_field, y0, t, method=name))
    assert solvers.info(name).order == solvers.info(f"torchdiffeq:{name}").order


def test_torchdiffeq_options_pass_through():
    y0 = torch.tensor([1.0, 0.0], dtype=torch.float64)
    t = torch.linspace(0.0, 1.0, 3, dtype=torch.float64)
    options = {"first_step": 0.01, "max_step": 0.05}
    got = node_rl.solve(_field, y0, t, "torchdiffeq:dopri5", rtol=1e-5, atol=1e-7, options=options)
    assert torch.equal(got, torchdiffeq.odeint(_field, y0, t, method="dopri5", rtol=1e-5, atol=1e-7, options=options))
    _, stats = node_rl.solve(_field, y0, t, "torchdiffeq:dopri5", options=options, return_stats=True)
    assert stats.steps >= 20  # max_step=0.05 over [0, 1]


def test_torchdiffeq_stats_count_evaluations_and_steps():
    calls = []

    def counted(t, y):
        calls.append(float(t))
        return -50.0 * (y - torch.cos(t))

    y0 = torch.tensor([0.0], dtype=torch.float64)
    t = torch.tensor([0.0, 1.0], dtype=torch.float64)
    # A first step far too large forces rejections.
    _, stats = node_rl.solve(counted, y0, t, "torchdiffeq:dopri5", rtol=1e-6, atol=1e-8, options={"first_step": 0.5},
                             return_stats=True)
    assert stats.nfe == len(calls)
    assert stats.rejected >= 1 and stats.steps >= 1
    # dopri5 in torchdiffeq: one evaluation at t0, then six per attempted step.
    assert stats.nfe == 1 + 6 * (stats.steps + stats.rejected)


def test_torchdiffeq_fixed_grid_stats():
    _, stats = node_rl.solve(_field, torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]), "torchdiffeq:rk4",
                             step_size=0.1, return_stats=True)
    assert stats.steps == 10 and stats.nfe == 40 and stats.rejected == 0


def test_torchode_rows_step_independently():
    rates = torch.tensor([[1.0], [10.0], [100.0]], dtype=torch.float64)
    y0 = torch.ones(3, 1, dtype=torch.float64)
    t = torch.linspace(0.0, 1.0, 4, dtype=torch.float64)
    for name in ("torchode:dopri5", "torchode:tsit5"):
        ys, stats = node_rl.solve(lambda t, y: -rates * y, y0, t, name, rtol=1e-8, atol=1e-10, return_stats=True)
        assert ys.shape == (4, 3, 1)
        torch.testing.assert_close(ys[..., 0], torch.exp(-t[:, None] * rates[:, 0]), rtol=1e-6, atol=1e-9)
        for key in ("nfe", "steps", "rejected"):
            assert stats[key].shape == (3,) and stats[key].dtype == torch.long
        # The stiffer the row, the more steps it needs; the easy row is not dragged along.
        assert stats.steps[0] < stats.steps[1] < stats.steps[2]


def test_torchode_equals_torchode_called_directly():
    y0 = torch.tensor([[1.0, 0.0], [0.2, 0.3]], dtype=torch.float64)
    t = torch.linspace(0.0, 2.0, 5, dtype=torch.float64)
    ours = node_rl.solve(lambda t, y: torch.cat([y[:, 1:], -y[:, :1]], dim=1), y0, t, "torchode:tsit5",
                         rtol=1e-6, atol=1e-8)
    term = torchode.ODETerm(lambda t, y: torch.cat([y[:, 1:], -y[:, :1]], dim=1))
    solver = torchode.AutoDiffAdjoint(torchode.Tsit5(term=term), torchode.IntegralController(1e-8, 1e-6, term=term))
    direct = solver.solve(torchode.InitialValueProblem(y0=y0, t_eval=t.expand(2, -1)))
    assert torch.equal(ours, direct.ys.transpose(0, 1))


def test_torchode_shapes_and_time_argument():
    seen = []

    def field(t, y):
        seen.append(tuple(t.shape))
        return -y

    t = torch.tensor([0.0, 1.0])
    ys, stats = node_rl.solve(field, torch.ones(3), t, "torchode:dopri5", return_stats=True)
    assert ys.shape == (2, 3) and seen[0] == () and stats.nfe.shape == ()
    seen.clear()
    ys = node_rl.solve(field, torch.ones(4, 2, 3), t, "torchode:dopri5")
    assert ys.shape == (2, 4, 2, 3) and seen[0] == (4, 1, 1)
    torch.testing.assert_close(ys[-1], torch.full((4, 2, 3), math.exp(-1.0)), rtol=1e-5, atol=1e-6)


def test_torchode_step_budget_raises_solver_error():
    with pytest.raises(solvers.SolverError, match=r"torchode:dopri5: solve stopped at t=.*max steps"):
        node_rl.solve(lambda t, y: -1000.0 * y, torch.ones(2, 1), torch.tensor([0.0, 1.0]), "torchode:dopri5",
                      options={"max_steps": 5})
