"""Public names of a package that load on first use (PEP 562 module ``__getattr__``).

node_rl, node_rl.ppo and node_rl.compare export names whose modules import torch, gymnasium and every
solver backend (seconds), which a command's ``--help`` or tabulating finished runs does not need.
"""

from __future__ import annotations

import importlib


def lazy_names(package: str, where: dict, namespace: dict, modules=()):
    """``(__getattr__, __dir__)`` for ``package``: each name in ``where`` is imported from its module (relative
    to the package) when first asked for, then kept in ``namespace`` (the package's globals) as a plain
    attribute; each name in ``modules`` is a subpackage loaded the same way."""
    def __getattr__(name):
        if name in where:
            value = getattr(importlib.import_module(where[name], package), name)
        elif name in modules:
            value = importlib.import_module(f".{name}", package)
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        namespace[name] = value
        return value

    def __dir__():
        return sorted({*namespace, *where, *modules})

    return __getattr__, __dir__
