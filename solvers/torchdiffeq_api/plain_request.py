"""What an ``odeint`` call must be for an in-house path to serve it, and torchdiffeq's tuple states.

Both in-house paths (the fixed grids, ``grid``; the adaptive pairs, ``adaptive``) serve only calls they
recognise as plain and well formed: no step callbacks on ``func``, a 1-D floating ``t`` without a
gradient, strictly monotonic, and a tensor state (or a tuple of them) on ``t``'s device. Anything else
goes to torchdiffeq, so that its results, warnings and errors stay its own.
"""

from __future__ import annotations

from typing import Optional

import torch

# torchdiffeq 0.2.5's step callbacks on func (misc._all_callback_names and their _adjoint forms), written out
# so that checking a call does not import torchdiffeq (and scipy with it); a test holds them to torchdiffeq's.
STEP_CALLBACKS = ("callback_step", "callback_accept_step", "callback_reject_step")
CALLBACKS = STEP_CALLBACKS + tuple(f"{name}_adjoint" for name in STEP_CALLBACKS)


def has_callbacks(func) -> bool:
    """Whether ``func`` carries any of torchdiffeq's step callbacks (which only torchdiffeq calls)."""
    return any(hasattr(func, name) for name in CALLBACKS)


def plain_call(func, y0, t, *, complex_ok: bool) -> bool:
    """Whether ``func``, ``y0`` and ``t`` are a call an in-house path may serve (see the module's list)."""
    if has_callbacks(func):
        return False
    if not (isinstance(t, torch.Tensor) and t.dim() == 1 and t.is_floating_point() and not t.requires_grad):
        return False
    states = y0 if isinstance(y0, tuple) else (y0,)
    if not states or not all(isinstance(s, torch.Tensor) and (s.is_floating_point() or (complex_ok and s.is_complex()))
                             and s.device == t.device for s in states):
        return False
    if len(t) > 1:
        steps = t[1:] - t[:-1]
        if not (bool((steps > 0).all()) or bool((steps < 0).all())):
            return False  # torchdiffeq's own assertion names the problem
    return True


def flattened(func, y0) -> tuple:
    """``(func, y0, shapes)`` on torchdiffeq's flat state: a tuple state is joined into one tensor and
    ``func`` sees it split again; ``shapes`` is None for a tensor state."""
    if not isinstance(y0, tuple):
        return func, y0, None
    shapes = [s.shape for s in y0]

    def flat(t, y):
        return torch.cat([slope.reshape(-1) for slope in func(t, split(y, (), shapes))])

    return flat, torch.cat([s.reshape(-1) for s in y0]), shapes


def split(flat: torch.Tensor, leading: tuple, shapes) -> tuple:
    """The tuple state of ``flat`` (whose trailing dimension holds the joined state), ``leading`` kept."""
    out, start = [], 0
    for shape in shapes:
        end = start + shape.numel()
        out.append(flat[..., start:end].view((*leading, *shape)))
        start = end
    return tuple(out)


def as_odeint_returns(ys: torch.Tensor, t: torch.Tensor, shapes: Optional[list]):
    """torchdiffeq's layout of the solution: a tuple for a tuple state."""
    return ys if shapes is None else split(ys, (len(t),), shapes)
