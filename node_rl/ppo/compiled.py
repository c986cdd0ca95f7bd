"""``--compile``: a function run through ``torch.compile``, or eagerly when compiling fails.

At PPO's sizes a step costs more in per-op dispatch than in arithmetic, which is what compiling
removes: inductor fuses the ops into a few C++ kernels, and its C++ wrapper (``cpp_wrapper``) calls
them without a Python line per kernel. Measured on HalfCheetah-v5 (``python -m node_rl.bench ppo``,
docs/ppo.md): it pays for the minibatch loss of both torsos and for the NODE torso's rollout forward,
not for the MLP's rollout forward (a compiled call costs about 50 us of guards and dispatch, more
than that whole forward eagerly).

A compiled run must give the same bits whatever its process compiled before (a grid's worker trains
run after run, and a resume may land in a worker that trained another cell first). Two things would
let that history in: dynamo marks an input dynamic once the same function has seen two sizes of it,
and compiles dynamic-shape kernels from then on; and its caches (with their recompile limit) are
per process. So each training session starts from a cleared cache (``start_afresh``) and compiles
with ``dynamic=False``: the kernels a run uses are those a fresh process would compile.
"""

from __future__ import annotations

import sys
from typing import Callable

import torch

INDUCTOR_OPTIONS = {"cpp_wrapper": True}


def start_afresh() -> None:
    """Forgets what this process compiled before (see the module's docstring); inductor's on-disk cache
    stays, so compiling the same graphs again takes seconds."""
    torch.compiler.reset()


class CompiledOrEager:
    """``torch.compile(function)`` until compiling fails, then ``function`` itself, with one warning.

    Compiling happens on the first call (and again if the inputs change kind). When the compiled call
    raises, the call is repeated eagerly: if that works, compiling was what failed (no C++ compiler, an op
    inductor cannot lower) and later calls stay eager; if it raises too, that is the function's own error
    (a diverged ODE, say), raised as it would be without compiling."""

    def __init__(self, function: Callable, what: str):
        self.function, self.what = function, what
        self.compiled = torch.compile(function, dynamic=False, options=INDUCTOR_OPTIONS)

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
