"""The in-house explicit tableaux against an independent implementation of the same method."""

import math

import pytest
import torch

import node_rl
from node_rl import solvers
from node_rl.solvers.explicit.tableaux import RK4_THREE_EIGHTHS

F64 = torch.float64


@pytest.fixture
def three_eighths():
    name = "test_rk4_three_eighths"
    solvers.register(name, tableau=RK4_THREE_EIGHTHS)
    yield name
    solvers.unregister(name)


def test_the_three_eighths_rule_is_torchdiffeqs_rk4_on_its_grid(three_eighths):
    field = lambda t, y: -y + torch.sin(3 * t) * y.flip(-1)
    y0 = torch.tensor([1.0, -0.5], dtype=F64)
    t = torch.linspace(0.0, 2.0, 21, dtype=F64)  # outputs on the step grid: no interpolation on either side
    ours = node_rl.solve(field, y0, t, three_eighths, options={"steps": 1})
    theirs = node_rl.solve(field, y0, t, "torchdiffeq:rk4", step_size=0.1)
    torch.testing.assert_close(ours, theirs, rtol=1e-13, atol=1e-15)
    classical = node_rl.solve(field, y0, t, "rk4", options={"steps": 1})
    assert float((classical - theirs).abs().max()) > 1e-7  # a different method, as torchdiffeq's rk4 is


def test_the_three_eighths_rule_converges_at_fourth_order(three_eighths):
    exact = math.exp(-1.0)
    errors = [abs(float(node_rl.solve(lambda t, y: -y, torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                                      three_eighths, options={"steps": n})[-1]) - exact) for n in (10, 20)]
    assert 14 < errors[0] / errors[1] < 18
