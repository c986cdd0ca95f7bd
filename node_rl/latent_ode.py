"""``LatentODEBlock``: encoder -> neural ODE in a latent space -> decoder (the paper's Fig. 3).

    x --encoder--> h(0) --dh/dt = f_theta(h, t) from 0 to t1--> h(t1) --decoder--> y

The integration goes through ``node_rl.solve``, so any registered method works
with its own controls: ``steps`` for fixed-step methods, ``rtol``/``atol`` for
adaptive ones, and an ``adjoint`` mode for the gradients. The statistics of the
last forward pass are kept (``last_stats``, ``nfe``) for logging.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn
from torch.nn import functional as F

from . import solvers
from .solvers import SolveConfig, SolverError, SolveStats, registry
from .solvers.explicit.runge_kutta import FixedGridRK
from .solvers.solve import run_final
from .solvers.validation import all_finite, check_adjoint, check_options, check_step_controls, check_tolerances


class TimeDependentField(nn.Module):
    """``f_theta(h, t) = W2 tanh(W1 h + t w + b1) + b2`` (the paper's eq. 10).

    Time enters the hidden layer through its own weight vector ``w``: the same as
    feeding ``t`` as an extra input column, without building ``[h, t]`` on every
    evaluation. ``t`` may be 0-d or one time per row (``(B, 1)``, per-sample methods).
    """

    def __init__(self, latent_dim: int, hidden: int):
        super().__init__()
        self.input = nn.Linear(latent_dim, hidden)
        self.time = nn.Parameter(torch.empty(hidden).uniform_(-1 / math.sqrt(latent_dim), 1 / math.sqrt(latent_dim)))
        self.output = nn.Linear(hidden, latent_dim)

    def forward(self, t: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        # The solver calls this once per stage, and at small batches Python costs as much as the arithmetic:
        # the layers' tensors are read straight from their dicts (nn.Module.__getattr__ costs about 1 us a
        # lookup, as much as a small matmul) and passed to F.linear instead of calling the layers.
        inner, outer = self._modules["input"]._parameters, self._modules["output"]._parameters
        hidden = torch.addcmul(F.linear(h, inner["weight"], inner["bias"]), t, self._parameters["time"])
        return F.linear(torch.tanh(hidden), outer["weight"], outer["bias"])

    def bound(self):
        """This field as a plain function of ``(t, h)`` for one solve, with the weights' transposes taken once
        instead of at every stage: ``F.linear`` on a 2-d input is ``addmm(bias, x, weight.t())``, so calling
        ``addmm`` with the transposes made beforehand gives the same bits for less (an RK4 step has four
        stages). Built per solve, so that the transposes are views of the current weights in the current
        autograd graph."""
        inner, outer = self._modules["input"]._parameters, self._modules["output"]._parameters
        first_bias, time_weight, second_bias = inner["bias"], self._parameters["time"], outer["bias"]
        first_t, second_t = inner["weight"].t(), outer["weight"].t()

        def field(t: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
            if h.ndim != 2:  # F.linear's other path (matmul, then the bias)
                return self.forward(t, h)
            hidden = torch.addcmul(torch.addmm(first_bias, h, first_t), t, time_weight)
            return torch.addmm(second_bias, torch.tanh(hidden), second_t)
        return field


class LinearTanh(nn.Sequential):
    """``tanh(W x + b)``: an ``nn.Sequential`` of ``nn.Linear`` and ``nn.Tanh`` (its parameters and checkpoint
    keys are ``0.weight``, ``0.bias``) whose forward calls the functional ops itself. Each ``nn.Module`` call
    costs about 3 us, as much as the linear layer at a rollout's batch of one; the ops, and so the results,
    are the same. Module hooks on the two children are not run."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__(nn.Linear(in_features, out_features), nn.Tanh())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        linear = self._modules["0"]._parameters
        return torch.tanh(F.linear(x, linear["weight"], linear["bias"]))

    def bound(self):
        """This layer as a plain function while its weights keep their values (a rollout), with the transpose
        ``F.linear`` takes on every call taken once: ``addmm(bias, x, weight.t())`` is ``F.linear`` on a
        2-d input, so the bits are the same."""
        linear = self._modules["0"]._parameters
        weight_t, bias = linear["weight"].t(), linear["bias"]
        return lambda x: torch.tanh(torch.addmm(bias, x, weight_t)) if x.ndim == 2 else self.forward(x)


def has_hooks(module: nn.Module) -> bool:
    """Whether calling ``module`` would run hooks (its own or global ones), as ``Module.__call__`` checks."""
    from torch.nn.modules import module as module_impl
    return bool(module._forward_hooks or module._forward_pre_hooks or module._backward_hooks
                or module._backward_pre_hooks or module_impl._global_forward_hooks
                or module_impl._global_forward_pre_hooks or module_impl._global_backward_hooks
                or module_impl._global_backward_pre_hooks)


def check_rows(x, encoder_weight: torch.Tensor) -> None:
    """A ``LatentODEBlock`` input: a non-empty ``(batch, in_features)`` tensor.

    Refused before any work, as ``node_rl.solve`` refuses a bad ``y0`` (an empty batch
    included: the backends disagree on one, some returning it, others failing inside
    torch). Only the type and shape are read, so a pass costs no host sync; a non-finite
    row is named once the solve fails on it (``LatentODEBlock._latent``). The dtype is
    left to the encoder: torch's error names both dtypes, and autocast mixes them on purpose.
    """
    if isinstance(x, torch.Tensor) and x.ndim == 2 and x.shape[0] > 0 and x.shape[1] == encoder_weight.shape[1]:
        return
    in_features = encoder_weight.shape[1]
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"LatentODEBlock takes a torch.Tensor of shape (batch, in_features={in_features}), "
                        f"got {type(x).__name__}")
    if x.ndim != 2:
        raise ValueError(f"LatentODEBlock takes (batch, in_features) inputs, here (B, {in_features}) with B >= 1, "
                         f"got shape {tuple(x.shape)}")
    if x.shape[0] == 0:
        raise ValueError(f"LatentODEBlock got an empty batch (shape {tuple(x.shape)}); a batch needs at least one row")
    raise ValueError(f"LatentODEBlock was built with in_features={in_features}, got rows of {x.shape[1]} "
                     f"(shape {tuple(x.shape)})")


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


class _LastPass:
    """What the last forward pass leaves behind: its stats and, for the reconstruction
    loss, its input and ``h(t1)`` with what they depended on.

    A plain object, so that recording costs attribute stores rather than
    ``nn.Module.__setattr__`` calls."""

    def __init__(self):
        self.stats: Optional[SolveStats] = None
        self.latent = None
        self._key = None

    @staticmethod
    def _key_of(x, block):
        return id(x), x._version, tuple(p._version for p in block.parameters()), torch.is_grad_enabled()

    def remember(self, x, latent, block):
        self.latent, self._key = latent, self._key_of(x, block)

    def latent_for(self, x, block):
        """The remembered latent if it was computed from this ``x`` as it is now, else None."""
        if self.latent is None or self._key != self._key_of(x, block):
            return None
        if self.latent.is_inference() or (torch.is_grad_enabled() and not self.latent.requires_grad):
            return None
        return self.latent


class LatentODEBlock(nn.Module):
    """Maps ``(B, in_features)`` to ``(B, out_features)`` through a neural ODE in a latent space.

    Args:
        in_features, out_features: sizes of the input and output rows.
        latent_dim: size of the latent state ``h`` the ODE evolves.
        hidden: width of the vector field's hidden layer.
        method: any name from ``node_rl.solvers.available()``.
        t1: integration time (from 0).
        steps: steps of a fixed-step method over ``[0, t1]`` (default 4); not used by
            adaptive methods, which take ``rtol``/``atol``.
        adjoint: ``None``, ``"backsolve"`` or ``"checkpoint"`` (see ``node_rl.solve``).
        options: further method options, passed to ``node_rl.solve``.
        reconstruction: add a head mapping ``h(t1)`` back to the input, for an
            autoencoder loss (``reconstruction_loss``).
    """

    def __init__(self, in_features: int, out_features: int, *, latent_dim: int, hidden: int, method: str = "rk4",
                 t1: float = 1.0, steps: Optional[int] = None, adjoint: Optional[str] = None, rtol: float = 1e-3,
                 atol: float = 1e-4, options: Optional[dict] = None, reconstruction: bool = False):
        super().__init__()
        for name, value in (("in_features", in_features), ("out_features", out_features), ("latent_dim", latent_dim),
                            ("hidden", hidden)):
            _positive_int(name, value)
        info = solvers.info(method)  # ValueError listing the methods for an unknown name
        if not (isinstance(t1, (int, float)) and math.isfinite(t1) and t1 > 0):
            raise ValueError(f"t1 must be a positive finite number, got {t1!r}")
        if info.adaptive and steps is not None:
            raise ValueError(f"steps applies to fixed-step methods; {method} is adaptive: use rtol/atol")
        options = dict(options or {})
        step_size = None
        if not info.adaptive:
            steps = _positive_int("steps", 4 if steps is None else steps)
            if "steps" in info.options:
                options.setdefault("steps", steps)
            else:  # torchdiffeq's fixed-grid methods take a step size instead
                step_size = float(t1) / steps
        if adjoint is None and "checkpoint" not in info.adjoint_modes:
            raise ValueError(f"{method} solves through numpy and gives gradients only with adjoint='backsolve'; "
                             "build the block with adjoint='backsolve'")
        self.method, self.t1, self.adjoint = method, float(t1), adjoint
        # The request is checked here once, like node_rl.solve would on every call;
        # forward passes then go straight to the integrator.
        options = check_options(info, options)
        check_tolerances(info, rtol, atol)
        check_step_controls(info, step_size, options)
        check_adjoint(info, adjoint, nn.Module(), None)
        self._config = SolveConfig(method=method, rtol=rtol, atol=atol, step_size=step_size, options=options)
        self.encoder = LinearTanh(in_features, latent_dim)
        self.field = TimeDependentField(latent_dim, hidden)
        self.decoder = LinearTanh(latent_dim, out_features)
        self.reconstruction = nn.Linear(latent_dim, in_features) if reconstruction else None
        self._restore_runtime_state()

    # The registry method (closures of the backends) and the last pass (tensors with a graph)
    # are rebuilt rather than copied or pickled: copy.deepcopy and torch.save(model) work.
    def _restore_runtime_state(self):
        self._method = registry.get(self.method)
        stepper, steps = self._method.integrate, self._config.options.get("steps")
        # An in-house fixed-grid stepper, which torch.compile can trace whole (see integrate), and its stats.
        self._traceable = stepper if isinstance(stepper, FixedGridRK) and self.adjoint is None and steps else None
        if self._traceable is not None:
            self._traced_stats = SolveStats(nfe=stepper.stages * steps, steps=steps, rejected=0)
        self._last_pass = _LastPass()
        self._times: dict = {}

    def __getstate__(self):
        state = self.__dict__.copy()
        for key in ("_method", "_last_pass", "_times", "_traceable", "_traced_stats"):
            state.pop(key, None)
        return state

    def __setstate__(self, state):
        super().__setstate__(state)
        self._restore_runtime_state()

    def _time_span(self, like: torch.Tensor) -> torch.Tensor:
        """``[0, t1]`` in ``like``'s dtype and device, made once per kind (from the float, not a rounded copy)."""
        key = (like.dtype, like.device)
        span = self._times.get(key)
        if span is None:
            span = self._times[key] = torch.tensor([0.0, self.t1], dtype=like.dtype, device=like.device)
        return span

    def integrate(self, h0: torch.Tensor) -> torch.Tensor:
        """``h(t1)`` from ``h(0)``."""
        field = self._modules["field"]
        if self._traceable is not None and torch.compiler.is_compiling():
            # Traced by torch.compile (PPO's --compile): the stepper itself, over the grid as Python floats, so
            # that the graph stays whole. The solve's own entry would split it twice: reading the times off
            # their tensor and the finiteness check are host syncs. A state gone non-finite shows up in what
            # the caller computes from it (PPO checks its loss and the environments' observations).
            self._last_pass.stats = self._traced_stats
            return self._traceable.traced_advance(field.bound(), h0, 0.0, self.t1, self._config.options["steps"])
        params = tuple(p for p in field.parameters() if p.requires_grad) if self.adjoint == "backsolve" else None
        # Module.__call__ costs about 5 us, once per stage: call the bound field unless a hook needs the call
        # (or an adjoint, which solves again later, needs the module).
        func = field if self.adjoint is not None or has_hooks(field) else field.bound()
        latent, self._last_pass.stats = run_final(self._method, func, h0, self._time_span(h0), self._config,
                                                  self.adjoint, params)
        return latent

    def _check_rows(self, x) -> None:
        check_rows(x, self._modules["encoder"]._modules["0"]._parameters["weight"])

    def _latent(self, x: torch.Tensor) -> torch.Tensor:
        """``h(t1)`` for rows ``x`` that passed ``check_rows``."""
        try:
            return self.integrate(self.encoder(x))
        except SolverError as error:
            # Looked at only once the solve failed, so that a pass that works pays nothing for it
            # (solve itself refuses a non-finite y0 up front, at a host sync).
            if not all_finite(x):
                raise ValueError("LatentODEBlock got an input with nan or inf values; its rows must be "
                                 "finite") from error
            raise

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_rows(x)
        latent = self._latent(x)
        if self.reconstruction is not None:
            self._last_pass.remember(x, latent, self)
        return self.decoder(latent)

    def bound(self):
        """This block as a plain function of ``x`` while its parameters keep their values (a rollout): the
        layers bound once (see ``LinearTanh.bound``) and, for an in-house fixed-grid method, the stepper
        called directly over the grid ``node_rl.solve`` would use, then checked for finiteness as the solve
        checks it. The same ops as ``forward``, so the same bits, at less Python per call. The block itself
        where that does not hold: other methods, an adjoint, a reconstruction head, hooks."""
        field = self._modules["field"]
        if self._traceable is None or self.reconstruction is not None or has_hooks(field):
            return self
        encode, decode, bound_field = self.encoder.bound(), self.decoder.bound(), field.bound()
        stepper, steps, ends = self._traceable, self._config.options["steps"], {}
        encoder_weight = self._modules["encoder"]._modules["0"]._parameters["weight"]

        def forward(x: torch.Tensor) -> torch.Tensor:
            check_rows(x, encoder_weight)
            h0 = encode(x)
            end = ends.get(h0.dtype)
            if end is None:  # t1 as the solve reads it off the time tensor, in this dtype
                end = ends[h0.dtype] = self._time_span(h0).tolist()[-1]
            latent = stepper.advance(bound_field, h0, 0.0, end, steps, h0)
            if not all_finite(latent):
                return self(x)  # the solve's own path locates the failing step and raises SolverError
            self._last_pass.stats = self._traced_stats
            return decode(latent)
        return forward

    def reconstruction_loss(self, x: torch.Tensor) -> torch.Tensor:
        """Mean squared error of the input rebuilt from ``h(t1)``.

        Reuses the latent of the last forward pass when that pass was on this very ``x``
        (unchanged since), with the same parameters and with a graph if one is needed now;
        otherwise runs the encoder and the ODE again.
        """
        if self.reconstruction is None:
            raise ValueError("this block has no reconstruction head; build it with reconstruction=True")
        self._check_rows(x)
        latent = self._last_pass.latent_for(x, self)
        if latent is None:
            latent = self._latent(x)
        return torch.mean((self.reconstruction(latent) - x) ** 2)

    @property
    def traceable(self) -> bool:
        """Whether ``torch.compile`` traces this block's forward whole: an in-house fixed-grid method (euler,
        midpoint, rk4) without an adjoint. Other methods run, compiled, in pieces between graph breaks."""
        return self._traceable is not None

    @property
    def last_stats(self) -> Optional[SolveStats]:
        """``SolveStats`` of the last forward pass (None before the first)."""
        return self._last_pass.stats

    @property
    def nfe(self) -> float:
        """Vector-field evaluations of the last forward pass (mean over rows for per-sample methods)."""
        if self.last_stats is None or self.last_stats.nfe is None:
            return float("nan")
        nfe = self.last_stats.nfe
        return float(nfe.float().mean()) if isinstance(nfe, torch.Tensor) else float(nfe)

    def extra_repr(self) -> str:
        config = self._config
        controls = f", rtol={config.rtol}, atol={config.atol}" if self._method.info.adaptive else ""
        return (f"method={self.method!r}, t1={self.t1}, options={config.options}{controls}"
                + (f", adjoint={self.adjoint!r}" if self.adjoint else ""))
