"""The input checks of ``LatentODEBlock``: its constructor's arguments (sizes, and the solve request it makes
once, as ``node_rl.solve`` would check it on every call) and the rows each pass takes (``check_rows``).

Kept apart from the block so that the class reads as its model; the fast paths (``fast_paths``) check rows
with the same function.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn

from .. import solvers
from ..solvers import SolveConfig
from ..solvers.validation import check_adjoint, check_options, check_step_controls, check_tolerances


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def check_sizes(**sizes) -> None:
    """Each size (``in_features=3``, ...) a positive int, checked in the order given."""
    for name, value in sizes.items():
        _positive_int(name, value)


def solve_config(method: str, t1, steps: Optional[int], adjoint: Optional[str], rtol: float, atol: float,
                 options: Optional[dict]) -> SolveConfig:
    """The block's solve request over ``[0, t1]``, checked here once, like ``node_rl.solve`` would on every
    call, so that forward passes go straight to the integrator. ``steps`` defaults to 4 for a fixed-step
    method and becomes the ``steps`` option, or a step size for torchdiffeq's fixed-grid methods."""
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
    options = check_options(info, options)
    check_tolerances(info, rtol, atol)
    check_step_controls(info, step_size, options)
    check_adjoint(info, adjoint, nn.Module(), None)
    return SolveConfig(method=method, rtol=rtol, atol=atol, step_size=step_size, options=options)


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
