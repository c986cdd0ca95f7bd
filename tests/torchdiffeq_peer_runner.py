"""Runs torchdiffeq 0.2.5's own test suite against ``node_rl`` in place of ``torchdiffeq``.

``python tests/torchdiffeq_peer_runner.py PEER_DIR JUNIT_XML [pytest args...]``

The suite's files stay unchanged: the name ``torchdiffeq`` is bound to the ``node_rl``
module before they import it (the way the suite's README describes). The real
torchdiffeq is imported first, under its own submodule names, because ``node_rl``'s
odeint hands it the calls that the in-house stepper does not serve.
"""

import os
import sys

import pytest

import node_rl
import torchdiffeq  # noqa: F401  (loaded before its name is rebound)

SUITE_FILES = ("api_tests.py", "event_tests.py", "gradient_tests.py", "norm_tests.py", "odeint_tests.py")


def main(argv) -> int:
    peer_dir, junit_xml, *extra = argv
    sys.modules["torchdiffeq"] = node_rl
    sys.path.insert(0, peer_dir)
    # The suite's folder is shared and read-only to us: no caches or bytecode are written there.
    sys.dont_write_bytecode = True
    files = [os.path.join(peer_dir, name) for name in SUITE_FILES]
    return pytest.main([*files, "-q", "-p", "no:cacheprovider", "--rootdir", peer_dir, "-o", "addopts=",
                        "--junitxml", junit_xml, *extra])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
