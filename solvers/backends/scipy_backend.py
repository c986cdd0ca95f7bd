"""scipy's stiff solvers (BDF, Radau, LSODA) behind the registry, with torch Jacobians.

Forward: ``scipy.integrate.solve_ivp`` on the flattened state in float64 on the
CPU, with ``jac`` from torch autograd (block-diagonal over the rows of a batched
``y0``; a user ``options["jac"]`` replaces it). ``func`` and the Jacobian are
evaluated in ``y0``'s dtype and device (float64 for scipy-level accuracy), and
results come back in them. ``options["max_nfe"]`` bounds the evaluations of ``func``
(solve_ivp has no step budget of its own).

Gradients: only ``adjoint="backsolve"``. The adjoint ``a' = -J^T a`` runs backwards
from each output time to the previous one with the same scipy method, using the
forward solve's dense output for ``y(t)`` (a stiff state cannot be integrated
backwards in time); parameter gradients ``int a^T df/dtheta dt`` are summed by
5-point Gauss-Legendre quadrature on every step of that backward solve.
"""

from __future__ import annotations

import numpy as np
import scipy.integrate
import scipy.linalg
import scipy.sparse
import torch

from ..errors import SolverError
from ..implicit.jacobian import JacobianSource
from ..implicit.newton import effective_rtol
from ..registry import Method, MethodInfo, SolveConfig
from ..rowwise import RowwiseField, as_rows
from ..stats import SolveStats
from ..validation import check_numeric_options, check_outputs_finite, gradient_needed, refuse_dtypes

_METHODS = {  # name: (order, options scipy takes, sparse Jacobians)
    "BDF": (0, ("first_step", "max_step", "jac", "max_nfe"), True),
    "Radau": (5, ("first_step", "max_step", "jac", "max_nfe"), True),
    "LSODA": (0, ("first_step", "max_step", "min_step", "jac", "max_nfe"), False),
}
# solve_ivp has no step budget; this bound on evaluations of func stands in for one.
DEFAULT_MAX_NFE = 200_000
# solve_ivp shrinks its step when func returns nan/inf and tries again (LSODA even carries
# on with a non-finite state); a field that keeps doing so makes it crawl until the budget.
# This many non-finite evaluations end the solve instead.
MAX_NON_FINITE_EVALUATIONS = 1000


class _BudgetExhausted(Exception):
    pass


class _KeepsReturningNonFinite(Exception):
    pass
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(5)


class _TorchProblem:
    """``func`` and its Jacobian as numpy functions of a flat float64 state."""

    def __init__(self, func, y0: torch.Tensor, t: torch.Tensor, config: SolveConfig, sparse: bool):
        rows, state_shape, batched = as_rows(y0)
        self.rows_shape = rows.shape
        self.y_shape, self.dtype, self.device = y0.shape, y0.dtype, y0.device
        self.time_dtype = t.dtype
        self.field = RowwiseField(func, state_shape, batched, config.method, per_row_time=False, time_dtype=t.dtype)
        self.jacobian = JacobianSource(self.field, config.options.get("jac"))
        self.sparse = sparse
        self.method = config.method
        self.max_nfe = config.options.get("max_nfe", DEFAULT_MAX_NFE)
        # func is evaluated in y0's dtype: an rtol below 100 eps of it asks for more than its
        # values can give, and the error control crawls until the budget (scipy itself raises
        # rtol to 100 eps of float64, its own dtype; radau5 does the same).
        self.rtol = effective_rtol(config.rtol, y0.dtype) if not isinstance(config.rtol, torch.Tensor) else config.rtol
        self.evaluations = 0
        self.non_finite = 0
        self.user_error = None
        self.last_time = float(t.detach()[0])

    def tensor(self, flat: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(flat, dtype=torch.float64).to(self.device, self.dtype).reshape(self.rows_shape)

    def times(self, s: float) -> torch.Tensor:
        return torch.full((self.rows_shape[0],), s, dtype=torch.float64, device=self.device)

    def fun(self, s, flat):
        self.evaluations += 1
        if np.isfinite(s):  # scipy evaluates at t=nan once a nan derivative has spoilt its step size
            self.last_time = float(s)
        if self.evaluations > self.max_nfe:
            raise _BudgetExhausted()
        with torch.no_grad():
            out = self.users(self.field, self.times(s), self.tensor(flat)).double().cpu().numpy().ravel()
        if not np.isfinite(out).all():
            self.non_finite += 1
            if self.non_finite > MAX_NON_FINITE_EVALUATIONS:
                raise _KeepsReturningNonFinite()
        return out

    def users(self, call, *args):
        """``call(*args)``, remembering an exception raised by the user's func or jac (which must
        reach the caller unchanged, not as a scipy failure)."""
        try:
            return call(*args)
        except Exception as error:
            self.user_error = error
            raise

    def jac(self, s, flat):
        blocks = self.users(self.jacobian, self.times(s), self.tensor(flat)).double().cpu().numpy()
        if self.sparse:
            return scipy.sparse.block_diag(list(blocks), format="csc")
        return scipy.linalg.block_diag(*blocks)

    def vjp(self, s, flat_y, flat_a, params):
        """``(a^T df/dy, a^T df/dparams)`` at ``(s, y)``."""
        with torch.enable_grad():
            y = self.tensor(flat_y).requires_grad_(True)
            f = self.users(self.field, self.times(s), y)
            cotangent = self.tensor(flat_a)
            grads = torch.autograd.grad(f, (y, *params), cotangent, allow_unused=True)
        return [torch.zeros_like(x) if g is None else g for g, x in zip(grads, (y, *params))]


def _solve(problem: _TorchProblem, fun, jac, y_start, t_span, config: SolveConfig, scipy_method: str,
           adjoint: bool = False):
    # The backward solves run over single output intervals: a first step chosen for the
    # whole forward interval may not fit in them.
    skip = ("jac", "max_nfe", "first_step") if adjoint else ("jac", "max_nfe")
    options = {k: v for k, v in config.options.items() if k not in skip}
    if "first_step" in options:  # solve_ivp refuses a first step longer than the interval
        options["first_step"] = min(options["first_step"], abs(t_span[1] - t_span[0]))
    try:
        solution = scipy.integrate.solve_ivp(fun, t_span, y_start, method=scipy_method, rtol=problem.rtol,
                                             atol=config.atol, jac=jac, dense_output=True, **options)
    except _BudgetExhausted:
        raise SolverError(problem.method, problem.last_time,
                          f"evaluation budget exhausted ({problem.max_nfe} evaluations of func); "
                          "raise options['max_nfe']", budget=True) from None
    except _KeepsReturningNonFinite:
        raise SolverError(problem.method, problem.last_time,
                          f"func returned nan or inf {MAX_NON_FINITE_EVALUATIONS} times, and scipy {scipy_method} "
                          "cannot get past") from None
    except (RuntimeError, np.linalg.LinAlgError) as error:
        if error is problem.user_error:
            raise
        raise SolverError(problem.method, problem.last_time, f"scipy {scipy_method} failed: {error}") from error
    if solution.status != 0:
        raise SolverError(problem.method, float(solution.t[-1]), f"scipy {scipy_method}: {solution.message}")
    return solution


def _forward(problem, t, config, scipy_method):
    times = t.detach().double().cpu().numpy()
    solution = _solve(problem, problem.fun, problem.jac, _flat(problem, problem.y0_rows), (times[0], times[-1]),
                      config, scipy_method)
    ys = solution.sol(times).T  # (T, N)
    ys[0] = _flat(problem, problem.y0_rows)
    check_outputs_finite(torch.from_numpy(ys), t.detach().cpu(), problem.method)
    stats = SolveStats(nfe=int(solution.nfev), steps=len(solution.t) - 1, rejected=None)
    return solution, ys, stats


def _flat(problem, rows: torch.Tensor) -> np.ndarray:
    return rows.detach().double().cpu().numpy().ravel()


class _ScipyAdjoint(torch.autograd.Function):
    @staticmethod
    def forward(ctx, problem, t, config, scipy_method, stats_out, y0_rows, *params):
        solution, ys, stats = _forward(problem, t, config, scipy_method)
        stats_out.append(stats)
        ctx.problem, ctx.config, ctx.scipy_method, ctx.solution = problem, config, scipy_method, solution
        ctx.times = t.detach().double().cpu().numpy()
        ctx.save_for_backward(*params)
        return torch.as_tensor(ys, dtype=torch.float64).to(y0_rows.device, y0_rows.dtype).reshape(
            len(ctx.times), *y0_rows.shape)

    @staticmethod
    def backward(ctx, grad_ys):
        problem, times, forward = ctx.problem, ctx.times, ctx.solution
        params = ctx.saved_tensors
        grads = grad_ys.detach().double().cpu().numpy().reshape(len(times), -1)
        adjoint = grads[-1].copy()
        param_grads = [torch.zeros_like(p) for p in params]

        def adjoint_rhs(s, a):
            return -_flat(problem, problem.vjp(s, forward.sol(s), a, ())[0])

        def adjoint_jac(s, a):
            matrix = problem.jac(s, forward.sol(s))
            return -matrix.T.tocsc() if problem.sparse else -matrix.T

        for i in range(len(times) - 1, 0, -1):
            backward = _solve(problem, adjoint_rhs, adjoint_jac, adjoint, (times[i], times[i - 1]), ctx.config,
                              ctx.scipy_method, adjoint=True)
            if params:
                _accumulate_parameter_gradients(problem, forward, backward, params, param_grads)
            adjoint = backward.y[:, -1] + grads[i - 1]
        grad_y0 = torch.as_tensor(adjoint, dtype=torch.float64).to(problem.device, problem.dtype)
        return (None, None, None, None, None, grad_y0.reshape(problem.rows_shape), *param_grads)


def _accumulate_parameter_gradients(problem, forward, backward, params, param_grads):
    """``+= int a^T df/dtheta dt`` over the backward solve, by Gauss-Legendre on each of its steps."""
    for start, end in zip(backward.t[:-1], backward.t[1:]):
        half, middle = (end - start) / 2, (end + start) / 2
        for node, weight in zip(_GAUSS_NODES, _GAUSS_WEIGHTS):
            s = middle + half * node
            contributions = problem.vjp(s, forward.sol(s), backward.sol(s), params)[1:]
            # The gradient is the integral in the forward direction, and the backward solve
            # runs against it: hence the minus sign (whichever way t runs).
            for k, contribution in enumerate(contributions):
                param_grads[k] -= half * weight * contribution


def _make(name: str) -> Method:
    order, options, sparse = _METHODS[name]
    method_name = f"scipy:{name}"

    def setup(func, y0, t, config):
        check_numeric_options(method_name, config.options, positive=("first_step", "max_step", "max_nfe"),
                              non_negative=("min_step",))
        refuse_dtypes(method_name, y0, ("complex", torch.float16, torch.bfloat16),
                      "the state goes through scipy as float64, which would drop an imaginary part, and func "
                      "evaluated in half precision is too coarse for solve_ivp's error control")
        problem = _TorchProblem(func, y0, t, config, sparse)
        problem.y0_rows = as_rows(y0)[0]
        return problem

    def integrate(func, y0, t, config):
        problem = setup(func, y0, t, config)
        start = torch.full((problem.rows_shape[0],), float(t[0]), dtype=torch.float64)
        if gradient_needed(problem.field, start.to(y0.device), problem.y0_rows):
            raise ValueError(f"{method_name} solves through numpy, so adjoint=None would return no gradient; "
                             "use adjoint='backsolve'")
        _, ys, stats = _forward(problem, t, config, name)
        out = torch.as_tensor(ys, dtype=torch.float64).to(y0.device, y0.dtype).reshape(len(t), *y0.shape)
        return out, stats

    def backsolve(func, y0, t, config, params):
        problem = setup(func, y0, t, config)
        stats_out: list = []
        ys = _ScipyAdjoint.apply(problem, t, config, name, stats_out, problem.y0_rows, *params)
        return ys.reshape(len(t), *y0.shape), stats_out[0]

    # Radau IIA is L-stable; variable-order BDF (and LSODA, which uses it) is not beyond order 2.
    info = MethodInfo(name=method_name, backend="scipy", order=order, adaptive=True, implicit=True,
                      l_stable=name == "Radau",
                      adjoint_modes=(None, "backsolve"), options=options, budget=("max_nfe", DEFAULT_MAX_NFE),
                      description=f"scipy.integrate.solve_ivp(method='{name}') with torch Jacobians; "
                                  "gradients with adjoint='backsolve'")
    return Method(info=info, integrate=integrate, backsolve=backsolve)


def methods() -> list[Method]:
    return [_make(name) for name in _METHODS]
