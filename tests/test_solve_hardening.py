"""Issue 10 (hardening): default step budgets, empty states, messages that name the cause,
and what the solvers guide promises."""

import re
import time
from pathlib import Path

import pytest
import torch

import node_rl
from node_rl import solvers
from node_rl.solvers import SolverError, adaptive_methods
from node_rl.solvers.backends import scipy_backend, torchdiffeq_backend, torchdiffeq_options, torchode_backend
from node_rl.solvers.implicit import radau

F64 = torch.float64


def stiff(t, y):
    # Fast relaxation (rate 1e6) onto cos(t): an explicit method's step is bounded by
    # its stability region, ~3e-6, so [0, 1] takes ~3e5 steps.
    return -1e6 * (y - torch.cos(t))


STIFF_T = torch.linspace(0, 1, 3)

# Where each backend reads the default of its budget option during a solve.
DEFAULT_BUDGETS = {
    "torchdiffeq": (torchdiffeq_options, "DEFAULT_MAX_NUM_STEPS"),
    "node_rl": (adaptive_methods, "DEFAULT_MAX_NUM_STEPS"),  # the in-house explicit pairs
    "torchode": (torchode_backend, "DEFAULT_MAX_STEPS"),
}
ADAPTIVE = [name for name in solvers.available() if solvers.info(name).adaptive]
EXPLICIT_ADAPTIVE = [name for name in ADAPTIVE if not solvers.info(name).implicit]


@pytest.mark.parametrize("name", ADAPTIVE)
def test_every_adaptive_method_has_a_default_budget_it_declares(name):
    record = solvers.info(name)
    assert record.budget is not None, f"{name} has no default step or evaluation budget"
    option, default = record.budget
    assert option in record.options  # and so it can be overridden
    # Far above what a non-stiff solve needs (the tests' and notebooks' largest is ~63000 attempted steps).
    assert isinstance(default, int) and default >= 100_000


def test_fixed_step_methods_declare_no_budget():
    assert all(solvers.info(name).budget is None for name in solvers.available() if not solvers.info(name).adaptive)


def _small_default_budget(monkeypatch, name, value):
    """Lowers the default budget of ``name``'s backend, so that running into it takes a moment."""
    backend = solvers.info(name).backend
    if name == "torchdiffeq:scipy_solver":
        # Defined in torchdiffeq_options, but the backend's _run applies it (an imported name of its own).
        monkeypatch.setattr(torchdiffeq_backend, "DEFAULT_MAX_NFE", value)
    elif backend in DEFAULT_BUDGETS:
        module, constant = DEFAULT_BUDGETS[backend]
        monkeypatch.setattr(module, constant, value)
    else:
        raise AssertionError(f"no default budget known for {name}")


@pytest.mark.parametrize("name", EXPLICIT_ADAPTIVE)
def test_a_stiff_problem_runs_into_the_default_budget(monkeypatch, name):
    # The real default takes about a minute to exhaust (test_the_real_default_budget_ends_a_stiff_solve);
    # here it is lowered to keep the test short. Before issue 10 there was no default and this ran for hours.
    _small_default_budget(monkeypatch, name, 300)
    options = {"solver": "RK45"} if name == "torchdiffeq:scipy_solver" else None
    start = time.perf_counter()
    with pytest.raises(SolverError) as caught:
        node_rl.solve(stiff, torch.zeros(2), STIFF_T, name, options=options)
    assert time.perf_counter() - start < 30
    message = str(caught.value)
    option = solvers.info(name).budget[0]
    assert "budget exhausted" in message and f"options['{option}']" in message and "300" in message
    assert "radau5" in message and "scipy:BDF" in message and "stiff" in message


@pytest.mark.parametrize("name", ["dopri5", "torchode:tsit5", "torchdiffeq:scipy_solver"])
def test_the_default_budget_can_be_raised(monkeypatch, name):
    _small_default_budget(monkeypatch, name, 300)
    option = solvers.info(name).budget[0]
    options = {option: 10**6}
    if name == "torchdiffeq:scipy_solver":
        options["solver"] = "RK45"
    # Mildly stiff: a few thousand steps, more than the lowered default allows.
    field = lambda t, y: -3e3 * (y - torch.cos(t))
    ys = node_rl.solve(field, torch.zeros(2, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), name, rtol=1e-6,
                       atol=1e-9, options=options)
    assert abs(float(ys[-1, 0]) - 0.5403) < 1e-3


def test_implicit_methods_keep_their_budgets():
    assert radau.DEFAULT_MAX_STEPS == solvers.info("radau5").budget[1]
    assert all(solvers.info(f"scipy:{name}").budget == ("max_nfe", scipy_backend.DEFAULT_MAX_NFE)
               for name in ("BDF", "Radau", "LSODA"))
    with pytest.raises(SolverError, match=r"step budget exhausted: 5 attempted steps; raise options\['max_steps'\]"):
        node_rl.solve(stiff, torch.zeros(2, dtype=F64), STIFF_T.double(), "radau5", options={"max_steps": 5})


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dopri5", "torchode:dopri5"])
def test_the_real_default_budget_ends_a_stiff_solve(name):
    start = time.perf_counter()
    with pytest.raises(SolverError, match="budget exhausted"):
        node_rl.solve(stiff, torch.zeros(2), STIFF_T, name)
    assert time.perf_counter() - start < 300  # about a minute on a laptop core


@pytest.mark.parametrize("shape", [(0,), (0, 2), (3, 0)], ids=str)
@pytest.mark.parametrize("name", solvers.available())
def test_an_empty_state_is_refused_up_front_by_every_method(name, shape):
    # Before issue 10: raw torch RuntimeErrors (radau5, scipy, torchode), "step size underflow
    # at t=nan" (dopri5), or an empty result (rk4).
    expected = re.escape(f"y0 has no elements (shape {tuple(shape)}); the initial state needs at least one")
    with pytest.raises(ValueError, match=expected):
        node_rl.solve(lambda t, y: -y, torch.zeros(shape, dtype=F64), torch.tensor([0.0, 1.0], dtype=F64), name)


def _nan_after_half(t, y):
    # Finite up to t = 0.5, nan beyond; t may be 0-d or (B, 1) (per-sample methods).
    return torch.where(t > 0.5, torch.full_like(y, float("nan")), -y)


def _nan_everywhere(t, y):
    return y * float("nan")


@pytest.mark.parametrize("field, where", [(_nan_everywhere, 0.0), (_nan_after_half, None)], ids=["always", "late"])
@pytest.mark.parametrize("name", solvers.available())
def test_a_nan_derivative_is_named_as_such_by_every_method(name, field, where):
    # Before issue 10: "step size underflow at t=nan" (dopri5), "Factor is exactly singular"
    # (scipy:BDF), "infinite norm" (torchode), "the state became non-finite" (the others).
    # Every method evaluates func somewhere in (0.5, 1] on this grid, even with one step per interval.
    t = torch.tensor([0.0, 0.75, 1.0], dtype=F64)
    with pytest.raises(SolverError) as caught:
        node_rl.solve(field, torch.ones(2, dtype=F64), t, name)
    error = caught.value
    found = re.search(r"func returned a non-finite value \(nan or inf\) at t=(\S+) for a finite state", str(error))
    assert found, str(error)
    assert error.method == name and error.t is not None and 0.0 <= error.t <= 1.0
    evaluated = float(found.group(1))
    assert evaluated == where if where is not None else 0.5 < evaluated <= 1.0


def test_inf_from_func_is_named_too_also_for_a_batch_and_backsolve():
    field = lambda t, y: torch.where(t > 0.5, torch.full_like(y, float("inf")), -y)
    t = torch.tensor([0.0, 1.0], dtype=F64)
    for name, kwargs in [("torchode:tsit5", {}), ("radau5", {}),
                         ("dopri5", dict(adjoint="backsolve", adjoint_params=())),
                         ("rk4", dict(adjoint="checkpoint", options={"steps": 8}))]:
        with pytest.raises(SolverError, match=r"func returned a non-finite value \(nan or inf\) at t=0\.[5-9]"):
            node_rl.solve(field, torch.ones(3, 2, dtype=F64, requires_grad=True), t, name, **kwargs)


def test_a_state_that_blows_up_is_not_blamed_on_func():
    # y' = y^2 blows up at t = 1 while func stays finite for every finite state it is given.
    with pytest.raises(SolverError) as caught:
        node_rl.solve(lambda t, y: y * y, torch.ones(1, dtype=F64), torch.tensor([0.0, 2.0], dtype=F64), "dopri5")
    assert "underflow" in caught.value.cause and "func returned" not in caught.value.cause


def test_a_budget_failure_is_not_run_again(monkeypatch):
    calls = []

    def counted(t, y):
        calls.append(1)
        return -1e6 * (y - torch.cos(t))

    with pytest.raises(SolverError) as caught:
        node_rl.solve(counted, torch.zeros(2), STIFF_T, "dopri5", options={"max_num_steps": 50})
    assert caught.value.budget and len(calls) < 50 * 6 + 20  # one run only (6 evaluations per dopri5 step)


@pytest.mark.parametrize("typed, suggested", [("RK4", "rk4"), ("Dopri5", "dopri5"), ("SCIPY:bdf", "scipy:BDF"),
                                              ("torchode:TSIT5", "torchode:tsit5")])
def test_a_method_name_in_the_wrong_case_gets_a_suggestion(typed, suggested):
    with pytest.raises(ValueError, match=f"unknown method '{typed}'. Did you mean '{suggested}'"):
        node_rl.solve(lambda t, y: -y, torch.ones(1), torch.tensor([0.0, 1.0]), method=typed)


def _guide() -> str:
    return (Path(__file__).resolve().parents[1] / "docs" / "solvers.md").read_text()


def test_a_fixed_step_cannot_see_a_large_step_error_that_stays_finite_and_the_guide_says_so():
    blow_up = lambda t, y: y * y  # y = 1 / (1 - t): infinite at t = 1
    t = torch.tensor([0.0, 2.0], dtype=F64)
    one_step = node_rl.solve(blow_up, torch.ones(1, dtype=F64), t, "rk4")
    # k = 1, 4, 25, 2601: y = 1 + 2/6 (1 + 8 + 50 + 2601), finite and wrong.
    assert float(one_step[-1, 0]) == pytest.approx(1 + 2660 / 3, rel=1e-12)
    with pytest.raises(SolverError):
        node_rl.solve(blow_up, torch.ones(1, dtype=F64), t, "dopri5")
    guide = " ".join(_guide().split())
    assert "never returns garbage silently" not in guide  # the claim this example disproves
    assert "one `rk4` step over `y' = y^2`, `y(0) = 1`, to `t = 2` returns 887.67" in guide
    assert "A fixed-step method" in guide and "has no error estimate" in guide


def test_the_guide_states_the_radau5_step_count_tolerance_that_is_checked():
    from node_rl.bench.stiff import STEP_RATIO_TARGET
    from test_stiff import SCIPY_RADAU_STEP_TOLERANCE

    guide = " ".join(_guide().split())
    # It used to say "the same number of steps as scipy's Radau", which no test checks.
    assert "same number of steps" not in guide
    assert (f"`tests/test_stiff.py` requires the Robertson `[0, 100]` counts to agree within "
            f"{SCIPY_RADAU_STEP_TOLERANCE:.0%}") in guide
    assert f"fails if radau5's exceed {STEP_RATIO_TARGET}x scipy's" in guide


def _bytes_held_for_backward(grad_fn) -> int:
    """Bytes of the tensors and numpy arrays an autograd graph keeps alive for its backward pass.

    Walks the graph's nodes (their saved tensors and, for Python autograd Functions, the
    context's attributes) and the solver objects and scipy solutions they hold; not the
    user's func (a plain function) or a method's own caches (the registry's Method).
    """
    import numpy as np

    from node_rl.solvers.registry import Method

    seen, storages, arrays, stack = set(), {}, {}, [grad_fn]
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, Method):
            continue
        seen.add(id(obj))
        if isinstance(obj, torch.Tensor):
            storage = obj.untyped_storage()
            storages[storage.data_ptr()] = max(storages.get(storage.data_ptr(), 0), storage.nbytes())
        elif isinstance(obj, np.ndarray):
            base = obj if obj.base is None else obj.base
            arrays[id(base)] = base.nbytes
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack.extend(obj)
        elif isinstance(obj, dict):
            stack.extend(obj.values())
        elif hasattr(obj, "next_functions"):  # an autograd node
            stack.extend(node for node, _ in obj.next_functions if node is not None)
            try:
                stack.extend(obj.saved_tensors)
            except (AttributeError, RuntimeError):
                pass
            stack.extend(getattr(obj, name) for name in dir(obj) if name.startswith("_saved_"))
            stack.extend(getattr(obj, "__dict__", {}).values())
        elif type(obj).__module__.startswith(("node_rl.solvers", "scipy.integrate")) and hasattr(obj, "__dict__"):
            stack.extend(vars(obj).values())
    return sum(storages.values()) + sum(arrays.values())


def _backsolve_graph_bytes(name, steps):
    record = solvers.info(name)
    matrix = torch.tensor([[-1.0, 0.3], [0.2, -2.0]], dtype=F64)
    if not record.adaptive:
        controls = dict(step_size=1.0 / steps) if record.backend == "torchdiffeq" else dict(options={"steps": steps})
    else:  # max_step forces the step count up
        controls = dict(rtol=1e-3, atol=1e-6, options={"max_step": 1.0 / steps})
        if name == "torchdiffeq:scipy_solver":
            controls["options"]["solver"] = "RK45"
    ys = node_rl.solve(lambda t, y: y @ matrix.T, torch.ones(4, 2, dtype=F64, requires_grad=True),
                       torch.tensor([0.0, 1.0], dtype=F64), name, adjoint="backsolve", adjoint_params=(), **controls)
    return _bytes_held_for_backward(ys.grad_fn)


def test_the_guide_lists_exactly_the_methods_whose_backsolve_memory_grows_with_the_steps():
    grows, constant = set(), set()
    for name in solvers.available():
        if "backsolve" not in solvers.info(name).adjoint_modes:
            continue
        few, many = _backsolve_graph_bytes(name, 20), _backsolve_graph_bytes(name, 160)
        if many == few:
            constant.add(name)
        else:
            assert many > 4 * few, f"{name}: {few} -> {many} bytes for 8x the steps"
            grows.add(name)
    assert grows and constant
    guide = " ".join(_guide().split())
    # It used to say of backsolve, for every method, "Memory does not grow with the number of steps".
    listed = re.search(r'per-step memory with `adjoint="backsolve"`: (.*?); every other method: memory '
                       r'independent of the number of steps', guide)
    assert listed, "the guide's list of per-step-memory methods is missing"
    assert set(re.findall(r"`([^`]+)`", listed.group(1))) == grows
