"""torchdiffeq's AssertionErrors in the forward solve, each row of the translation table triggered for real.

solvers/backends/torchdiffeq_errors.py translates them by a table of (text in torchdiffeq 0.2.5's
message, translation); these tests make torchdiffeq itself fail, so that a torchdiffeq that rewords
an assertion fails here rather than turning a budget or an underflow into "rejected the request".
The same failures in odeint_adjoint's backward solve are in test_backsolve_errors.py.
"""

import re

import pytest
import torch

import node_rl
from node_rl.solvers import SolverError
from node_rl.solvers.backends.torchdiffeq_errors import STIFF_HINT, TRANSLATIONS

F64 = torch.float64


def test_every_row_of_the_table_has_a_trigger_below():
    # A new row needs its own test here (and in test_backsolve_errors.py for the backward solve).
    assert [pattern for pattern, _ in TRANSLATIONS] == ["underflow", "max_num_steps", "non-finite"]


def test_a_step_size_underflow():
    # y' = y^2 blows up at t = 1: the step shrinks to nothing just past it.
    with pytest.raises(SolverError) as caught:
        node_rl.solve(lambda t, y: y * y, torch.ones(1, dtype=F64), torch.tensor([0.0, 2.0], dtype=F64),
                      "torchdiffeq:dopri5")
    error = caught.value
    assert re.fullmatch(r"step size underflow \(underflow in dt [0-9.e+-]+\)", error.cause), error.cause
    assert error.finite and not error.budget and error.t == pytest.approx(1.0, abs=1e-6)
    assert isinstance(error.__cause__, AssertionError) and "underflow in dt" in str(error.__cause__)


def test_a_step_budget_exhausted():
    with pytest.raises(SolverError) as caught:
        node_rl.solve(lambda t, y: -y, torch.ones(1), torch.tensor([0.0, 100.0]), "torchdiffeq:dopri5",
                      options={"max_num_steps": 3})
    error = caught.value
    assert error.cause == ("step budget exhausted (max_num_steps exceeded (3>=3): torchdiffeq counts attempted steps "
                           f"per output interval); raise options['max_num_steps'], or {STIFF_HINT}")
    assert error.budget and error.finite and 0.0 < error.t < 100.0


def test_a_state_that_became_non_finite():
    # A constant derivative has no error estimate to speak of, so the step that overflows the
    # state is accepted, and torchdiffeq's check of the next step's state fails.
    with pytest.raises(SolverError) as caught:
        node_rl.solve(lambda t, y: torch.full_like(y, 1e308), torch.full((1,), 1e308, dtype=F64),
                      torch.tensor([0.0, 10.0], dtype=F64), "torchdiffeq:dopri5")
    error = caught.value
    assert error.cause == "the state became non-finite (nan or inf)"
    assert not error.finite and not error.budget and 0.0 < error.t < 10.0
    assert isinstance(error.__cause__, AssertionError) and "non-finite values in state" in str(error.__cause__)


def test_any_other_assertion_of_torchdiffeq_s_is_a_rejected_request():
    # A grid that does not span t fails torchdiffeq's bare `assert time_grid[0] == t[0] and ...`.
    with pytest.raises(ValueError, match=r"^torchdiffeq:rk4: torchdiffeq rejected the request: $") as caught:
        node_rl.solve(lambda t, y: -y, torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64),
                      "torchdiffeq:rk4", options={"grid_constructor": lambda func, y0, t: t + 1})
    assert isinstance(caught.value.__cause__, AssertionError)


def test_the_user_s_own_assertion_in_the_forward_solve_is_not_rewritten():
    def checked(t, y):
        assert float(t) < 0.5, "my model invariant broke"
        return -y

    with pytest.raises(AssertionError, match="my model invariant broke"):
        node_rl.solve(checked, torch.ones(1, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), "torchdiffeq:dopri5")
