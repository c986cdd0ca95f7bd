"""``--compile``: a function run through ``torch.compile``, or eagerly when compiling fails.

At PPO's sizes a step costs more in per-op dispatch than in arithmetic, which is what compiling
removes: inductor fuses the ops into a few C++ kernels, and its C++ wrapper (``cpp_wrapper``) calls
them without a Python line per kernel. Measured on HalfCheetah-v5 (``python -m node_rl.ppo_bench``,
docs/ppo.md): it pays for the minibatch loss of both torsos and for the NODE torso's rollout forward,
not for the MLP's rollout forward (a compiled call costs about 50 us of guards and dispatch, more
than that whole forward eagerly).
"""

from __future__ import annotations

import sys
from typing import Callable

import torch

INDUCTOR_OPTIONS = {"cpp_wrapper": True}


class CompiledOrEager:
    """``torch.compile(function)`` until compiling fails, then ``function`` itself, with one warning.

    Compiling happens on the first call (and again if the inputs change kind). When the compiled call
    raises, the call is repeated eagerly: if that works, compiling was what failed (no C++ compiler, an op
    inductor cannot lower) and later calls stay eager; if it raises too, that is the function's own error
    (a diverged ODE, say), raised as it would be without compiling."""

    def __init__(self, function: Callable, what: str):
        self.function, self.what = function, what
        self.compiled = torch.compile(function, options=INDUCTOR_OPTIONS)

    def __call__(self, *args):
        if self.compiled is None:
            return self.function(*args)
        try:
            return self.compiled(*args)
        except Exception as error:  # noqa: BLE001 -- whatever compiling raised: the eager call tells which
            result = self.function(*args)  # an error of the function itself is raised here, as without compiling
            self.compiled = None
            first_line = (str(error).strip().splitlines() or [""])[0][:200]
            sys.stderr.write(f"warning: --compile: torch.compile failed for {self.what} ({type(error).__name__}: "
                             f"{first_line}); training goes on without compiling it\n")
            return result
