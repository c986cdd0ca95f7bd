"""What every in-house implicit method shares: the row layout, Jacobians, and the two
gradient paths of ``step`` around a method's graph-free forward solve."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .implicit_function_gradients import Coefficients, discrete_adjoint, replay
from .tableaux import ImplicitTableau
from .jacobian import JacobianSource
from ..registry import SolveConfig
from ..rowwise import RowwiseField, as_rows, from_rows
from ..validation import gradient_needed, refuse_dtypes

IMPLICIT_OPTIONS = ("jac", "max_steps")


@dataclass
class ImplicitSetup:
    field: RowwiseField
    jacobian: JacobianSource
    coefficients: Coefficients
    rows: torch.Tensor  # (B, D) initial state
    state_shape: tuple
    batched: bool


def host_serves(setup: ImplicitSetup, config: SolveConfig) -> bool:
    """Whether the host path takes this solve: one row, on the CPU, in float32/float64, with a Jacobian
    matrix (``options["jvp"]`` solves by GMRES on torch), at scalar tolerances."""
    rows = setup.rows
    return (rows.shape[0] == 1 and rows.device.type == "cpu" and rows.dtype in (torch.float32, torch.float64)
            and not setup.jacobian.matrix_free
            and not isinstance(config.rtol, torch.Tensor) and not isinstance(config.atol, torch.Tensor))


class ImplicitIntegrator:
    """Base of the in-house implicit methods.

    ``forward(setup, t, config, record) -> (outputs (T, B, D), records, stats)`` runs
    without a graph and, with ``record``, keeps the accepted steps that gradients are
    computed from (see ``step``). An adaptive method names its two runs of the one loop
    (``adaptive.py``): ``batched_run``, its stage kernels on torch, and ``host_run``, on
    Python floats and NumPy for one small CPU row (``host_serves``); the fixed-step methods
    override ``forward``.
    """

    per_row_time = False
    batched_run = host_run = None

    def __init__(self, tableau: ImplicitTableau):
        self.tableau = tableau

    def setup(self, func, y0, t, config: SolveConfig) -> ImplicitSetup:
        refuse_dtypes(config.method, y0, ("complex", torch.float16, torch.bfloat16),
                      "its Newton solves need torch.linalg, which has no float16/bfloat16 LU, and real arithmetic")
        rows, state_shape, batched = as_rows(y0)
        field = RowwiseField(func, state_shape, batched, config.method, per_row_time=self.per_row_time,
                             time_dtype=t.dtype)
        jac, jvp = config.options.get("jac"), config.options.get("jvp")
        if jac is not None and not callable(jac):
            raise TypeError(f"{config.method}: options['jac'] must be callable as jac(t, y), got {type(jac).__name__}")
        if jvp is not None and not callable(jvp):
            raise TypeError(f"{config.method}: options['jvp'] must be callable as jvp(t, y, v) -> J v, "
                            f"got {type(jvp).__name__}")
        if jac is not None and jvp is not None:
            raise ValueError(f"{config.method}: give options['jac'] (Newton systems factored) or options['jvp'] "
                             "(solved by GMRES), not both")
        return ImplicitSetup(field, JacobianSource(field, jac, jvp), Coefficients.of(self.tableau, rows), rows,
                             state_shape, batched)

    def forward(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        on_host = self.host_run is not None and host_serves(setup, config)
        run = self.host_run if on_host else self.batched_run
        return run(setup, t, config, record, self.tableau).solve()

    def __call__(self, func, y0, t, config: SolveConfig):
        setup = self.setup(func, y0, t, config)
        start = torch.full((setup.rows.shape[0],), float(t.detach()[0]), dtype=torch.float64, device=y0.device)
        differentiate = gradient_needed(setup.field, start, setup.rows)
        with torch.no_grad():
            outputs, records, stats = self.forward(setup, t, config, record=differentiate)
        if differentiate:
            outputs = replay(setup.field, setup.jacobian, setup.coefficients, setup.rows, records, len(t))
        return from_rows(outputs, setup.state_shape, setup.batched), stats

    def backsolve(self, func, y0, t, config: SolveConfig, params):
        setup = self.setup(func, y0, t, config)

        def run():
            with torch.no_grad():
                return self.forward(setup, t, config, record=True)

        outputs, stats = discrete_adjoint(run, setup.field, setup.jacobian, setup.coefficients, setup.rows, params)
        return from_rows(outputs, setup.state_shape, setup.batched), stats
