import pytest
import torch

import node_rl
from node_rl import solvers
from node_rl.solvers import ButcherTableau, SolveStats

DESIGN_NAMES = ["euler", "midpoint", "rk4", "dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun",
                "torchode:dopri5", "torchode:tsit5"]


@pytest.fixture
def user_method_name():
    name = "test_user_method"
    yield name
    if name in solvers.available():
        solvers.unregister(name)


def test_available_lists_the_design_names_and_every_torchdiffeq_method():
    from torchdiffeq._impl.odeint import SOLVERS

    names = solvers.available()
    assert names == sorted(names)
    for name in DESIGN_NAMES + [f"torchdiffeq:{n}" for n in SOLVERS]:
        assert name in names


@pytest.mark.parametrize("name", solvers.available())
def test_info_records_are_complete(name):
    record = solvers.info(name)
    assert record.name == name
    assert record.backend in {"node_rl", "torchdiffeq", "torchode", "scipy", "user"}
    assert isinstance(record.order, int) and record.order >= 0
    for flag in (record.adaptive, record.implicit, record.per_sample):
        assert isinstance(flag, bool)
    assert set(record.adjoint_modes) <= {None, "backsolve", "checkpoint"}


def test_info_of_the_main_families():
    assert [solvers.info(n).order for n in ("euler", "midpoint", "rk4")] == [1, 2, 4]
    assert all(solvers.info(n).backend == "node_rl" and not solvers.info(n).adaptive
               for n in ("euler", "midpoint", "rk4"))
    assert all(solvers.info(n).backend == "node_rl" and solvers.info(n).adaptive for n in ("dopri5", "bosh3", "tsit5"))
    assert all(solvers.info(n).backend == "torchdiffeq" for n in ("torchdiffeq:dopri5", "dopri8"))
    assert solvers.info("torchode:tsit5").per_sample and not solvers.info("dopri5").per_sample


def test_unknown_method_lists_what_is_available():
    with pytest.raises(ValueError) as error:
        solvers.info("rk5")
    message = str(error.value)
    assert "'rk5'" in message and "Did you mean 'rk4'" in message
    assert "dopri5" in message and "torchode:tsit5" in message
    with pytest.raises(ValueError, match="Available methods"):
        node_rl.solve(lambda t, y: y, torch.ones(1), torch.tensor([0.0, 1.0]), method="nope")


def test_register_a_tableau_gives_a_working_fixed_step_method(user_method_name):
    # Kutta's third-order method.
    kutta3 = ButcherTableau(c=(0, 0.5, 1), a=((), (0.5,), (-1, 2)), b=(1 / 6, 2 / 3, 1 / 6), order=3)
    record = solvers.register(user_method_name, tableau=kutta3)
    assert record.order == 3 and not record.adaptive and record.backend == "user"
    y0 = torch.tensor([1.0], dtype=torch.float64)
    ys, stats = node_rl.solve(lambda t, y: -y, y0, torch.tensor([0.0, 1.0], dtype=torch.float64),
                              user_method_name, options={"steps": 20}, return_stats=True)
    assert abs(float(ys[-1]) - torch.exp(torch.tensor(-1.0, dtype=torch.float64)).item()) < 1e-5
    assert stats.nfe == 60 and stats.steps == 20 and stats["rejected"] == 0


def test_register_a_function_and_its_adjoint_modes(user_method_name):
    def integrate(func, y0, t, config):
        return node_rl.solve(func, y0, t, "rk4", options={"steps": 50}, return_stats=True)

    solvers.register(user_method_name, integrate, order=4, description="rk4 in disguise")
    weight = torch.tensor([[-1.0, 0.5], [-0.5, -1.0]], dtype=torch.float64, requires_grad=True)
    y0 = torch.tensor([1.0, 2.0], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([0.0, 1.0], dtype=torch.float64)
    grads = {}
    for mode in (None, "backsolve", "checkpoint"):
        ys = node_rl.solve(lambda t, y: y @ weight.T, y0, t, user_method_name, adjoint=mode, adjoint_params=(weight,))
        grads[mode] = torch.autograd.grad(ys[-1].sum(), (y0, weight))
    for mode in ("backsolve", "checkpoint"):
        for got, want in zip(grads[mode], grads[None]):
            torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-9)


def test_register_rejects_bad_requests(user_method_name):
    with pytest.raises(ValueError, match="exactly one"):
        solvers.register(user_method_name)
    with pytest.raises(ValueError, match="built-in node_rl method and cannot be replaced"):
        solvers.register("rk4", tableau=solvers.tableaux.EULER, replace=True)
    with pytest.raises(ValueError, match="apply to integrate= methods"):
        solvers.register(user_method_name, tableau=solvers.tableaux.EULER, adjoint_modes=(None,))
    with pytest.raises(ValueError, match="sums to"):
        ButcherTableau(c=(0, 0.5), a=((), (0.4,)), b=(0, 1), order=2)
    with pytest.raises(ValueError, match="built-in"):
        solvers.unregister("rk4")
    solvers.register(user_method_name, tableau=solvers.tableaux.EULER)
    with pytest.raises(ValueError, match="already registered"):
        solvers.register(user_method_name, tableau=solvers.tableaux.EULER)
    solvers.register(user_method_name, tableau=solvers.tableaux.MIDPOINT, replace=True, options=("note",))
    assert solvers.info(user_method_name).order == 2
    assert solvers.info(user_method_name).options == ("steps", "max_steps", "note")


def test_user_integrate_with_the_wrong_output_shape_is_reported(user_method_name):
    solvers.register(user_method_name, lambda func, y0, t, config: y0, order=1)
    with pytest.raises(ValueError, match="must have shape"):
        node_rl.solve(lambda t, y: y, torch.ones(2), torch.tensor([0.0, 1.0]), user_method_name)


def test_user_integrate_returning_nan_is_a_solver_error(user_method_name):
    def integrate(func, y0, t, config):
        return torch.stack([y0, torch.full_like(y0, float("nan"))])

    solvers.register(user_method_name, integrate, order=1)
    with pytest.raises(solvers.SolverError, match="test_user_method: solve stopped at t=0: .*by t=1"):
        node_rl.solve(lambda t, y: y, torch.ones(2), torch.tensor([0.0, 1.0]), user_method_name)


def test_stats_read_as_attributes_and_keys():
    stats = SolveStats(nfe=4, steps=1, rejected=0)
    assert stats["nfe"] == stats.nfe == 4
    assert stats.as_dict() == {"nfe": 4, "steps": 1, "rejected": 0}
    with pytest.raises(KeyError, match="nfe, steps, rejected"):
        stats["nope"]


def test_the_solvers_guide_names_every_method():
    from pathlib import Path

    guide = (Path(__file__).resolve().parent.parent / "docs" / "solvers.md").read_text()
    missing = [name for name in solvers.available() if f"`{name}`" not in guide]
    assert not missing, f"docs/solvers.md does not mention {missing}"
