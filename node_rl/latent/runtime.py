"""The run-time state of a ``LatentODEBlock``, apart from its parameters and settings: the registry method,
the in-house fixed-grid stepper the fast paths call (``fast_paths``), the last pass (``LastPass``) and the
``[0, t1]`` tensors. Rebuilt rather than copied or pickled (the method holds the backends' closures, the
last pass tensors with a graph), so that ``copy.deepcopy`` and ``torch.save(model)`` work.
"""

from __future__ import annotations

from typing import Optional

import torch

from ..solvers import SolveStats, registry
from ..solvers.explicit.runge_kutta import FixedGridRK

RUNTIME_KEYS = ("_method", "_last_pass", "_times", "_traceable", "_traced_stats")
"""The block's attributes that ``restore_runtime_state`` makes and pickling leaves out."""


class LastPass:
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


def restore_runtime_state(block) -> None:
    """Makes ``block``'s run-time state (``RUNTIME_KEYS``) from its ``method``, ``adjoint`` and options."""
    block._method = registry.get(block.method)
    stepper, steps = block._method.integrate, block._config.options.get("steps")
    # An in-house fixed-grid stepper, which torch.compile can trace whole (see integrate), and its stats.
    block._traceable = stepper if isinstance(stepper, FixedGridRK) and block.adjoint is None and steps else None
    if block._traceable is not None:
        block._traced_stats = SolveStats(nfe=stepper.stages * steps, steps=steps, rejected=0)
    block._last_pass = LastPass()
    block._times = {}


def without_runtime_state(state: dict) -> dict:
    """A copy of a block's ``__dict__`` to pickle: without its run-time state."""
    state = state.copy()
    for key in RUNTIME_KEYS:
        state.pop(key, None)
    return state


def time_span(block, like: torch.Tensor) -> torch.Tensor:
    """``[0, t1]`` in ``like``'s dtype and device, made once per kind (from the float, not a rounded copy)."""
    key = (like.dtype, like.device)
    span = block._times.get(key)
    if span is None:
        span = block._times[key] = torch.tensor([0.0, block.t1], dtype=like.dtype, device=like.device)
    return span
