"""The torchdiffeq package that node-rl hands calls to, even where a program has bound the name
``torchdiffeq`` to node_rl.

That binding (``sys.modules["torchdiffeq"] = node_rl``) is the drop-in switch, and torchdiffeq's own test
suite runs against us that way. node_rl loads its solvers on first use, and torchdiffeq (which imports
scipy, most of a second at start-up) only when a call is handed to it, so either may load after the
binding: ``import torchdiffeq`` there would be node_rl, and a call handed to torchdiffeq would come back
to node_rl for ever.
"""

from __future__ import annotations

import importlib
import sys

_IMPL = None


def impl():
    """torchdiffeq's ``_impl`` package (which exports the same odeint, odeint_adjoint and odeint_event),
    imported on first use. Where the name ``torchdiffeq`` is bound to something else before the real package
    has loaded, the real one is loaded under its own name and the binding put back."""
    global _IMPL
    if _IMPL is None:
        bound = sys.modules.get("torchdiffeq")
        if "torchdiffeq._impl" not in sys.modules and bound is not None and bound.__name__ != "torchdiffeq":
            del sys.modules["torchdiffeq"]
            try:
                _IMPL = importlib.import_module("torchdiffeq._impl")
            finally:
                sys.modules["torchdiffeq"] = bound
        else:
            _IMPL = importlib.import_module("torchdiffeq._impl")
    return _IMPL


def impl_module(name: str):
    """The real ``torchdiffeq._impl.<name>`` module (``"misc"``, ``"odeint"``, ...)."""
    impl()
    return sys.modules[f"torchdiffeq._impl.{name}"]


def real_torchdiffeq():
    """torchdiffeq's public module, looked up at each call (a test or a user may patch its functions), or its
    _impl package where the name ``torchdiffeq`` is bound to something else."""
    implementation = impl()
    module = sys.modules.get("torchdiffeq")
    return module if module is not None and module.__name__ == "torchdiffeq" else implementation
