"""The torchdiffeq package that node-rl hands calls to, even where a program has bound the name
``torchdiffeq`` to node_rl.

That binding (``sys.modules["torchdiffeq"] = node_rl``) is the drop-in switch, and torchdiffeq's own test
suite runs against us that way. node_rl loads its solvers on first use, so they may be imported after
the binding: ``import torchdiffeq`` there would be node_rl, and a call handed to torchdiffeq would come
back to node_rl for ever.
"""

from __future__ import annotations

import importlib
import sys

# Loads the real package now if nothing has yet; once the name is bound, its _impl package (which exports
# the same odeint, odeint_adjoint and odeint_event) is still torchdiffeq's own.
_IMPL = importlib.import_module("torchdiffeq._impl")


def real_torchdiffeq():
    """torchdiffeq's public module, looked up at each call (a test or a user may patch its functions), or its
    _impl package where the name ``torchdiffeq`` is bound to something else."""
    module = sys.modules.get("torchdiffeq")
    return module if module is not None and module.__name__ == "torchdiffeq" else _IMPL
