"""The version is written once, in pyproject.toml: node_rl.__version__ and a run's provenance read the installed
distribution's metadata."""

import importlib.metadata
import re
from pathlib import Path

import node_rl
from node_rl.ppo import provenance

REPO = Path(__file__).resolve().parents[1]


def test_the_version_is_pyproject_s_read_from_the_installed_metadata():
    (written,) = re.findall(r'^version = "([^"]+)"$', (REPO / "pyproject.toml").read_text(), re.MULTILINE)
    assert written == "0.2.0"
    assert node_rl.__version__ == importlib.metadata.version("node-rl") == written


def test_a_run_s_provenance_records_that_version():
    assert provenance.this_machine()["node_rl"] == node_rl.__version__
