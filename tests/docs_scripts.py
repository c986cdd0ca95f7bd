"""The scripts under docs/ (not a package: each is run as ``python docs/...py``), loaded as modules for their
tests."""

from __future__ import annotations

import importlib.util
from pathlib import Path


def load_script(path: Path):
    """The module that running ``path`` defines, with its ``__name__`` the file's stem (not ``__main__``)."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
