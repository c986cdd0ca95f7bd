"""Both front doors of the in-house adaptive stepper, node_rl.solve's dopri5 and the node_rl.odeint drop-in, serve
exactly the calls ``explicit/served`` says they serve, and hand the rest to torchdiffeq."""

import numpy as np
import pytest
import torch

import node_rl
from node_rl.solvers.explicit import adaptive_rk
from node_rl.solvers.explicit.served import served

F64 = torch.float64


def _field(t, y):
    return -y * torch.cos(t)


# (what differs from a plain float64 call, whether the stepper serves it)
CALLS = {
    "plain": (dict(), True),
    "NumPy tolerances": (dict(rtol=np.float32(1e-6), atol=np.float64(1e-9)), True),
    "its own options": (dict(options={"first_step": 0.01, "safety": 0.8, "max_num_steps": 500, "dtype": F64}), True),
    "float32": (dict(dtype=torch.float32), True),
    "step_t": (dict(options={"step_t": torch.tensor([0.5], dtype=F64)}), False),
    "a float32 time dtype": (dict(options={"dtype": torch.float32}), False),
    "tensor tolerances": (dict(rtol=torch.tensor(1e-6, dtype=F64)), False),
    "a complex state": (dict(dtype=torch.complex128), False),
    "gradients through t": (dict(t_grad=True), False),
}


def _call(kwargs):
    dtype = kwargs.get("dtype", F64)
    y0 = torch.tensor([1.0, -0.5], dtype=dtype)
    t = torch.linspace(0.0, 1.0, 3, dtype=F64 if dtype.is_complex else dtype)
    if kwargs.get("t_grad"):
        t.requires_grad_(True)
    return y0, t, kwargs.get("rtol", 1e-6), kwargs.get("atol", 1e-9), kwargs.get("options", {})


@pytest.mark.parametrize("name", CALLS)
def test_the_registry_and_the_drop_in_serve_what_served_says(name, monkeypatch):
    kwargs, expected = CALLS[name]
    y0, t, rtol, atol, options = _call(kwargs)
    assert served(y0, t, rtol, atol, options) is expected
    solves = []
    original = adaptive_rk.AdaptiveRK.solve

    def counted(self, *args, **kwargs):
        solves.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(adaptive_rk.AdaptiveRK, "solve", counted)
    by_solve = node_rl.solve(_field, y0, t, "dopri5", rtol=rtol, atol=atol, options=dict(options))
    assert bool(solves) is expected, "node_rl.solve"
    solves.clear()
    by_odeint = node_rl.odeint(_field, y0, t, rtol=rtol, atol=atol, method="dopri5", options=dict(options))
    assert bool(solves) is expected, "node_rl.odeint"
    # Served or not, the two doors take torchdiffeq's steps: the same solution.
    torch.testing.assert_close(by_solve, by_odeint, rtol=1e-5, atol=1e-7)


def test_half_precision_is_refused_by_the_registry_whatever_the_options():
    y0, t = torch.ones(2, dtype=torch.float16), torch.tensor([0.0, 1.0], dtype=torch.float16)
    for options in ({}, {"step_t": torch.tensor([0.5], dtype=torch.float16)}):
        with pytest.raises(TypeError, match="float16"):
            node_rl.solve(_field, y0, t, "dopri5", options=options)
