"""Bad input fails early with a message that says what is allowed; failed solves raise SolverError."""

import pytest
import torch

import node_rl
from node_rl.solvers import SolverError

T = torch.tensor([0.0, 1.0])


def decay(t, y):
    return -y


@pytest.mark.parametrize("t, error, message", [
    (torch.tensor(1.0), ValueError, "1-D tensor"),
    (torch.zeros(2, 2), ValueError, "1-D tensor"),
    (torch.tensor([0.0]), ValueError, "at least two times"),
    (torch.tensor([0.0, 1.0, 0.5]), ValueError, "strictly increasing or strictly decreasing"),
    (torch.tensor([0.0, 0.0, 1.0]), ValueError, "strictly increasing or strictly decreasing"),
    (torch.tensor([0.0, float("nan")]), ValueError, "finite"),
    (torch.tensor([0, 1]), TypeError, "floating-point dtype"),
    (torch.tensor([0.0, 1.0], dtype=torch.float64), TypeError, r"t has dtype torch.float64 but y0 has torch.float32"),
    (torch.tensor([0.0, 1.0], device="meta"), ValueError, "same device"),
    ("0 to 1", TypeError, "1-D torch.Tensor"),
])
def test_bad_times(t, error, message):
    with pytest.raises(error, match=message):
        node_rl.solve(decay, torch.ones(2), t, "rk4")


def test_times_given_as_a_list_are_accepted():
    ys = node_rl.solve(decay, torch.ones(2, dtype=torch.float64), [0.0, 1.0], "rk4", options={"steps": 50})
    assert ys.dtype == torch.float64 and abs(float(ys[-1, 0]) - 0.36787944117) < 1e-8


@pytest.mark.parametrize("y0, error, message", [
    ([1.0, 2.0], TypeError, "y0 must be a torch.Tensor"),
    (torch.tensor([1, 2]), TypeError, "floating-point dtype"),
    (torch.tensor([1.0, float("inf")]), ValueError, "nan or inf"),
    (torch.tensor([float("nan"), 1.0]), ValueError, "nan or inf"),
])
def test_bad_initial_state(y0, error, message):
    with pytest.raises(error, match=message):
        node_rl.solve(decay, y0, T, "rk4")


@pytest.mark.parametrize("method", ["rk4", "dopri5", "torchode:dopri5", "torchdiffeq:rk4"])
def test_func_returning_the_wrong_shape_or_dtype(method):
    with pytest.raises(ValueError, match=r"returned shape \(3,\), but dy/dt must have the shape of y, \(2,\)"):
        node_rl.solve(lambda t, y: torch.ones(3), torch.ones(2), T, method)
    with pytest.raises(TypeError, match="returned dtype torch.float64"):
        node_rl.solve(lambda t, y: -y.double(), torch.ones(2), T, method)


def test_func_must_be_callable():
    with pytest.raises(TypeError, match="callable"):
        node_rl.solve("f", torch.ones(2), T)


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(rtol=-1e-3), ValueError, "rtol must be finite and non-negative"),
    (dict(atol=-1.0), ValueError, "atol must be finite and non-negative"),
    (dict(rtol=0.0, atol=0.0), ValueError, "at least one of rtol and atol must be positive"),
    (dict(rtol="tight"), TypeError, "rtol must be a number"),
    (dict(step_size=0.1), ValueError, "step_size applies to fixed-step methods"),
    (dict(options={"steps": 4}), ValueError, r"does not take options \['steps'\]; it accepts: norm"),
    (dict(options=[("steps", 4)]), TypeError, "options must be a dict"),
])
def test_bad_controls_for_an_adaptive_method(kwargs, error, message):
    with pytest.raises(error, match=message):
        node_rl.solve(decay, torch.ones(2), T, "dopri5", **kwargs)


@pytest.mark.parametrize("kwargs, message", [
    (dict(step_size=-0.1), "step_size must be finite and positive"),
    (dict(step_size=0.0), "step_size must be finite and positive"),
    (dict(options={"steps": 0}), r"options\['steps'\] must be a positive int"),
    (dict(options={"steps": 2.5}), r"options\['steps'\] must be a positive int"),
    (dict(step_size=0.1, options={"steps": 4}), "not both"),
    (dict(options={"rtol": 1e-3}), r"accepts: steps, max_steps"),
])
def test_bad_controls_for_a_fixed_step_method(kwargs, message):
    with pytest.raises(ValueError, match=message):
        node_rl.solve(decay, torch.ones(2), T, "rk4", **kwargs)


def blow_up(t, y):
    return y * y  # y' = y^2, y(0) = 1: y = 1 / (1 - t), infinite at t = 1


def test_fixed_step_non_finite_state_names_the_method_and_time():
    with pytest.raises(SolverError) as caught:
        node_rl.solve(blow_up, torch.ones(1), torch.tensor([0.0, 2.0]), "rk4", options={"steps": 40})
    error = caught.value
    assert error.method == "rk4" and 1.0 <= error.t <= 2.0
    assert "rk4: solve stopped at t=" in str(error) and "non-finite" in str(error)


def test_fixed_step_budget():
    with pytest.raises(SolverError, match=r"euler: solve stopped at t=0: the grid needs 1000 steps but max_steps=10"):
        node_rl.solve(decay, torch.ones(1), T, "euler", step_size=1e-3, options={"max_steps": 10})


def test_adaptive_step_size_underflow_or_blow_up_is_a_solver_error():
    with pytest.raises(SolverError) as caught:
        node_rl.solve(blow_up, torch.ones(1, dtype=torch.float64), torch.tensor([0.0, 2.0], dtype=torch.float64),
                      "dopri5")
    # The numerical blow-up sits within the error tolerance of the true one at t=1.
    assert caught.value.method == "dopri5" and 0.9 < caught.value.t < 1.01
    assert "underflow" in caught.value.cause or "non-finite" in caught.value.cause


def test_adaptive_step_budget():
    with pytest.raises(SolverError, match=r"dopri5: solve stopped at t=.*step budget exhausted"):
        node_rl.solve(decay, torch.ones(1), torch.tensor([0.0, 100.0]), "dopri5", options={"max_num_steps": 3})


def test_torchdiffeq_fixed_grid_non_finite_outputs_are_caught():
    with pytest.raises(SolverError, match=r"torchdiffeq:rk4: solve stopped at t=.*non-finite"):
        node_rl.solve(blow_up, torch.ones(1), torch.tensor([0.0, 1.0, 3.0]), "torchdiffeq:rk4", step_size=0.5)


def test_torchode_failure_is_a_solver_error():
    with pytest.raises(SolverError, match="torchode:tsit5: solve stopped at t="):
        node_rl.solve(blow_up, torch.ones(2, 1, dtype=torch.float64), torch.tensor([0.0, 2.0], dtype=torch.float64),
                      "torchode:tsit5")


def test_checkpointing_keeps_the_step_budget():
    with pytest.raises(SolverError, match="needs 50 steps but max_steps=20"):
        node_rl.solve(decay, torch.ones(1, requires_grad=True), torch.linspace(0.0, 1.0, 11), "rk4",
                      adjoint="checkpoint", options={"steps": 5, "max_steps": 20})


@pytest.mark.parametrize("options", [{"first_step": -0.1}, {"first_step": 0.0}, {"max_step": "a"},
                                     {"safety": float("nan")}])
@pytest.mark.parametrize("method", ["torchode:dopri5", "dopri5"])
def test_step_size_options_are_checked(method, options):
    with pytest.raises(ValueError, match="must be a positive finite number"):
        node_rl.solve(decay, torch.ones(2, 1), T, method, options=options)


def test_scipy_failure_is_a_solver_error():
    with pytest.raises(SolverError, match=r"torchdiffeq:scipy_solver: solve stopped at t=0.9: .*stopped early"):
        node_rl.solve(blow_up, torch.ones(1, dtype=torch.float64),
                      torch.tensor([0.0, 0.5, 0.9, 2.0], dtype=torch.float64), "torchdiffeq:scipy_solver",
                      options={"solver": "RK45"})


def test_the_user_s_own_assertions_are_not_rewritten():
    def checked(t, y):
        assert float(t) < 0.5, "my model invariant broke"
        return -y

    with pytest.raises(AssertionError, match="my model invariant broke"):
        node_rl.solve(checked, torch.ones(1), T, "dopri5")


@pytest.mark.parametrize("method", ["rk4", "euler", "torchdiffeq:rk4", "dopri5", "scipy:BDF"])
def test_torchdiffeqs_step_size_option_points_to_the_keyword(method):
    """Issue 30, item 5: options={"step_size": h} is torchdiffeq's spelling; solve takes step_size=."""
    with pytest.raises(ValueError) as caught:
        node_rl.solve(decay, torch.ones(2), T, method, options={"step_size": 0.1})
    message = str(caught.value)
    assert message.startswith(f"{method} does not take options ['step_size']") and "\n" not in message
    assert "step_size=" in message
    assert "node_rl.odeint accepts torchdiffeq's options={'step_size': ...} as is" in message
    if method in ("rk4", "euler", "torchdiffeq:rk4"):
        assert f"solve(func, y0, t, '{method}', step_size=0.1)" in message
        # ... which is what the message says: that call solves
        assert torch.isfinite(node_rl.solve(decay, torch.ones(2), T, method, step_size=0.1)).all()
    else:
        assert "is adaptive and takes no step size" in message


def test_odeint_takes_torchdiffeqs_step_size_option_as_is():
    """What the message above promises: odeint's fixed grid from t[0], as torchdiffeq's own."""
    torchdiffeq = pytest.importorskip("torchdiffeq")
    t = torch.tensor([0.0, 0.35, 1.0])  # outputs between grid points: interpolated, as torchdiffeq does
    ys = node_rl.odeint(decay, torch.ones(2), t, method="rk4", options={"step_size": 0.1})
    theirs = torchdiffeq.odeint(decay, torch.ones(2), t, method="rk4", options={"step_size": 0.1})
    torch.testing.assert_close(ys, theirs)
