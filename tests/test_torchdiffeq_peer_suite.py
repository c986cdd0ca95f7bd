"""torchdiffeq 0.2.5's own test suite, unchanged, run against ``node_rl`` in place of ``torchdiffeq``.

The suite lives outside this repository: in ``peer-tests/torchdiffeq-0.2.5`` under the
folder ``NODE_RL_PEER_TESTS`` names, else under ``../shared/`` next to this checkout or next
to the checkout it was cloned from (CI tests a fresh clone). Where it is absent, as on a
user's own clone, the test is skipped and says so; ``.ci/run`` sets
``NODE_RL_REQUIRE_PEER_TESTS=1``, which turns that skip into a failure. It runs in a
subprocess because the name ``torchdiffeq`` must be bound to ``node_rl`` before the suite
imports it.

What torchdiffeq passes, ours must pass. The one exception is
``TestMinMaxStep::test_min_max_step``, which torchdiffeq 0.2.5 itself fails with
scipy >= 1.17 (LSODA no longer honours ``min_step``: 191 evaluations, not < 50).
"""

import os
import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SUITE = "torchdiffeq-0.2.5"


def peer_folders() -> list:
    """Where the peer suites may be, in order."""
    if os.environ.get("NODE_RL_PEER_TESTS"):
        return [Path(os.environ["NODE_RL_PEER_TESTS"])]
    folders = [REPO.parent / "shared" / "peer-tests"]
    origin = subprocess.run(["git", "-C", str(REPO), "config", "--get", "remote.origin.url"],
                            capture_output=True, text=True).stdout.strip()
    if origin and Path(origin).is_dir():  # a clone of a local checkout
        folders.append(Path(origin).resolve().parent / "shared" / "peer-tests")
    return folders


# torchdiffeq 0.2.5 fails this one itself on this scipy; see the module docstring.
FAILS_UNDER_TORCHDIFFEQ_TOO = {("odeint_tests.TestMinMaxStep", "test_min_max_step")}
# 22 test methods in the suite: all but the one above pass under torchdiffeq.
SUITE_TESTS = 22

pytestmark = pytest.mark.peer


def test_torchdiffeq_suite_passes_against_node_rl(tmp_path):
    found = [folder / SUITE for folder in peer_folders() if (folder / SUITE).is_dir()]
    if not found:
        message = (f"torchdiffeq's test suite is not in {' or '.join(map(str, peer_folders()))} (it is not part "
                   f"of this repository; set NODE_RL_PEER_TESTS to the folder holding {SUITE}/)")
        if os.environ.get("NODE_RL_REQUIRE_PEER_TESTS") == "1":
            pytest.fail(message)
        pytest.skip(message)
    peer_dir = found[0]
    report = tmp_path / "junit.xml"
    result = subprocess.run(
        [sys.executable, str(REPO / "tests" / "torchdiffeq_peer_runner.py"), str(peer_dir), str(report)],
        capture_output=True, text=True, timeout=1800, env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    assert report.exists(), f"the peer suite did not run:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    cases = ElementTree.parse(report).getroot().iter("testcase")
    outcomes = {}
    for case in cases:
        key = (case.get("classname"), case.get("name"))
        bad = [child.tag for child in case if child.tag in ("failure", "error", "skipped")]
        # A test with failing subtests is reported more than once; its worst outcome counts.
        outcomes.setdefault(key, set()).update(bad or ["passed"])
    failed = {key for key, seen in outcomes.items() if seen & {"failure", "error", "skipped"}}
    unexpected = failed - FAILS_UNDER_TORCHDIFFEQ_TOO
    assert not unexpected, f"fails against node_rl but passes against torchdiffeq: {sorted(unexpected)}\n" \
                           f"{result.stdout[-6000:]}"
    assert len(outcomes) == SUITE_TESTS, f"expected the suite's {SUITE_TESTS} tests, ran {sorted(outcomes)}"
