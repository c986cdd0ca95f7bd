"""Fixtures shared across test modules."""

import pytest

from grid_helpers import GRID_ARGS


@pytest.fixture(scope="session")
def serial_grid(tmp_path_factory):
    """The parallel and Ray grids' reference: the same grid trained one run after another, in-process."""
    from node_rl.compare.__main__ import main
    out = tmp_path_factory.mktemp("serial-grid")
    assert main([*GRID_ARGS, "--out", str(out)]) == 0
    return out
