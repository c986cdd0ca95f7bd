"""``LatentODEBlock``: encoder -> neural ODE in a latent space -> decoder (the paper's Fig. 3).

    x --encoder--> h(0) --dh/dt = f_theta(h, t) from 0 to t1--> h(t1) --decoder--> y

The integration goes through ``node_rl.solve``, so any registered method works
with its own controls: ``steps`` for fixed-step methods, ``rtol``/``atol`` for
adaptive ones, and an ``adjoint`` mode for the gradients. The statistics of the
last forward pass are kept (``last_stats``, ``nfe``) for logging.

The block's parts live beside it in ``node_rl.latent``: its layers in ``layers``, the fast paths (bound
functions, the torch.compile trace, hook checks) in ``fast_paths``, the run-time state in ``runtime`` and the
input checks in ``checks``; the package re-exports the public names.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import torch
from torch import nn

from .fast_paths import bind_block, check_block_rows, has_hooks, integrand, traced_integrate
from .checks import check_rows, check_sizes, solve_config
from .layers import LinearTanh, TimeDependentField
from .runtime import restore_runtime_state, time_span, without_runtime_state
from ..solvers import SolverError, SolveStats
from ..solvers.run import run_final
from ..solvers.validation import all_finite

__all__ = ["LatentODEBlock", "LinearTanh", "TimeDependentField", "check_rows", "has_hooks"]


class LatentODEBlock(nn.Module):
    """Maps ``(B, in_features)`` to ``(B, out_features)`` through a neural ODE in a latent space.

    Args:
        in_features: size of the input rows.
        out_features: size of the output rows.
        latent_dim: size of the latent state ``h`` the ODE evolves.
        hidden: width of the vector field's hidden layer.
        method: any name from ``node_rl.solvers.available()``.
        t1: integration time (from 0).
        steps: steps of a fixed-step method over ``[0, t1]`` (default 4); not used by
            adaptive methods, which take ``rtol``/``atol``.
        rtol: relative tolerance of an adaptive method.
        atol: absolute tolerance of an adaptive method.
        adjoint: ``None``, ``"backsolve"`` or ``"checkpoint"`` (see ``node_rl.solve``).
        options: further method options, passed to ``node_rl.solve``.
        reconstruction: add a head mapping ``h(t1)`` back to the input, for an
            autoencoder loss (``reconstruction_loss``).
    """

    def __init__(self, in_features: int, out_features: int, *, latent_dim: int, hidden: int, method: str = "rk4",
                 t1: float = 1.0, steps: Optional[int] = None, adjoint: Optional[str] = None, rtol: float = 1e-3,
                 atol: float = 1e-4, options: Optional[dict] = None, reconstruction: bool = False):
        super().__init__()
        check_sizes(in_features=in_features, out_features=out_features, latent_dim=latent_dim, hidden=hidden)
        self._config = solve_config(method, t1, steps, adjoint, rtol, atol, options)  # checked once, here
        self.method, self.t1, self.adjoint = method, float(t1), adjoint
        self.encoder = LinearTanh(in_features, latent_dim)
        self.field = TimeDependentField(latent_dim, hidden)
        self.decoder = LinearTanh(latent_dim, out_features)
        self.reconstruction = nn.Linear(latent_dim, in_features) if reconstruction else None
        restore_runtime_state(self)

    # The registry method and the last pass are rebuilt rather than copied or pickled (runtime).
    def __getstate__(self):
        return without_runtime_state(self.__dict__)

    def __setstate__(self, state):
        super().__setstate__(state)
        restore_runtime_state(self)

    _time_span = time_span  # (like): [0, t1] in like's dtype and device, made once per kind
    _check_rows = check_block_rows  # (x): check_rows against the encoder's weight

    def integrate(self, h0: torch.Tensor) -> torch.Tensor:
        """``h(t1)`` from ``h(0)``."""
        if self._traceable is not None and torch.compiler.is_compiling():
            return traced_integrate(self, h0)  # torch.compile's trace: the stepper, the graph whole
        func, params = integrand(self)  # the field bound unless a hook or an adjoint needs the module
        latent, self._last_pass.stats = run_final(self._method, func, h0, self._time_span(h0), self._config,
                                                  self.adjoint, params)
        return latent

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

    if TYPE_CHECKING:  # torch types nn.Module.__call__ as returning Any; a checker learns the block's from here
        def __call__(self, x: torch.Tensor) -> torch.Tensor: ...

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_rows(x)
        latent = self._latent(x)
        if self.reconstruction is not None:
            self._last_pass.remember(x, latent, self)
        return self.decoder(latent)

    def bound(self):
        """This block as a plain function of ``x`` while its parameters keep their values (a rollout): the
        stepper called directly with the layers bound, same bits as ``forward`` (``fast_paths.bind_block``);
        the block itself for other methods, an adjoint, a reconstruction head or hooks."""
        return bind_block(self)

    def reconstruction_loss(self, x: torch.Tensor) -> torch.Tensor:
        """Mean squared error of the input rebuilt from ``h(t1)``: the last pass's latent when that pass was on
        this very ``x`` (unchanged since), with the same parameters and a graph if one is needed now; otherwise
        the encoder and the ODE run again."""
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
        stats = self.last_stats
        nfe = float("nan") if stats is None or stats.nfe is None else stats.nfe
        return float(nfe.float().mean()) if isinstance(nfe, torch.Tensor) else float(nfe)

    def extra_repr(self) -> str:
        config = self._config
        controls = f", rtol={config.rtol}, atol={config.atol}" if self._method.info.adaptive else ""
        return (f"method={self.method!r}, t1={self.t1}, options={config.options}{controls}"
                + (f", adjoint={self.adjoint!r}" if self.adjoint else ""))
