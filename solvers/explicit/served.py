"""Which adaptive calls the in-house stepper serves, decided here for both front doors: the registry's
dopri5, bosh3 and tsit5 (``adaptive_methods``) and the ``node_rl.odeint`` drop-in
(``torchdiffeq_api/adaptive``). What it does not serve goes to torchdiffeq, which has the same rules.

Served: a real float32 or float64 state, times that carry no gradient, finite real tolerances (not
tensors), and only the options the stepper has (``SERVED_OPTIONS``, plus a front door's own, such as
the registry's ``per_row``) with values torchdiffeq works with: a time ``dtype`` of float64 (the
stepper's times are float64), a callable ``norm``, positive step controls, a safety factor and a
``dfactor`` below 1, an ``ifactor`` above 1 (torchdiffeq runs with the others, but its steps never shrink,
or never end) and a positive int budget.
"""

from __future__ import annotations

import math
import numbers

import torch

SERVED_OPTIONS = ("norm", "first_step", "min_step", "max_step", "safety", "ifactor", "dfactor", "max_num_steps",
                  "dtype")
_POSITIVE = ("first_step", "max_step", "safety", "ifactor", "dfactor")


def served(y0: torch.Tensor, t: torch.Tensor, rtol, atol, options: dict, *, own_options: tuple = ()) -> bool:
    """Whether the in-house stepper serves this call exactly as torchdiffeq's rules say (``own_options``: the
    front door's options that only the stepper has)."""
    if y0.dtype not in (torch.float32, torch.float64) or (t.requires_grad and torch.is_grad_enabled()):
        return False
    if not (real(rtol) and real(atol) and rtol >= 0 and atol >= 0 and rtol + atol > 0):
        return False
    if any(key not in SERVED_OPTIONS and key not in own_options for key in options):
        return False
    if options.get("dtype", torch.float64) is not torch.float64:
        return False
    if "norm" in options and not callable(options["norm"]):
        return False
    if any(key in options and not (real(options[key]) and options[key] > 0) for key in _POSITIVE):
        return False
    if "min_step" in options and not (real(options["min_step"]) and options["min_step"] >= 0):
        return False
    steps = options.get("max_num_steps", 1)
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 1:
        return False
    return options.get("safety", 0.9) < 1 and options.get("dfactor", 0.2) < 1 and options.get("ifactor", 10.0) > 1


def real(value) -> bool:
    """A finite real number that is not a bool or a tensor (a NumPy scalar is one: torch reads it as a float)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
