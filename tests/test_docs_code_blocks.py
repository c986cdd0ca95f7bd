"""Every ```python block in README.md and docs/*.md runs as written (issue 30, item 2).

The rules a guide's author needs:

- Each block runs on its own, in a fresh ``python`` process whose working directory is an empty
  temporary folder (files a block writes, such as ``runs/...``, land there), within
  ``TIME_LIMIT_S``. Blocks do not build on each other: none in these guides needs an earlier one,
  so a block that uses a name must define or import it itself.
- A block that runs but takes longer (a training example with its real budget) carries
  ``<!-- slow: why -->`` on the line just above its fence: its test is marked ``slow``, so it
  runs only with ``-m slow``, within ``SLOW_TIME_LIMIT_S``.
- A block that cannot reasonably run here at all (trains for an hour, needs a GPU, a cluster or
  the network) carries ``<!-- not-run: why -->``; the test is then skipped with that reason.
- The text after the colon is required: a bare ``<!-- not-run -->`` or ``<!-- slow -->`` fails.
- A block that states a signature rather than calling anything (``solve(func, ..., *, rtol=...)``)
  carries ``<!-- signature: dotted.name -->``; instead of running it, its parameters are checked
  against the object's real signature (kinds, and the names and defaults of those with defaults;
  required positional names such as ``func`` or ``g`` are the guide's placeholders).

Only docs/*.md itself is read: docs/notebooks (tests/test_notebooks.py) and the data under
docs/results are not guides. Bash blocks are not run; tests/test_docs_claims.py checks their flags.
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
GUIDES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
TIME_LIMIT_S = 60
SLOW_TIME_LIMIT_S = 600
STDERR_TAIL_LINES = 25

FENCE_OPEN = re.compile(r"^(\s*)```python\s*$")
FENCE_CLOSE = re.compile(r"^\s*```\s*$")
MARKER = re.compile(r"^\s*<!--\s*(not-run|slow|signature)\b:?(.*?)-->\s*$")


@dataclass(frozen=True)
class Block:
    guide: str  # relative to the repository, e.g. "docs/solvers.md"
    line: int  # 1-based line of the opening fence
    code: str
    marker: str | None  # "not-run", "slow", "signature", "invalid" (a marker without its text) or None
    marker_value: str  # the reason, the dotted name, or what is wrong with the marker

    @property
    def where(self) -> str:
        return f"{self.guide}:{self.line}"


def blocks_in(text: str, guide: str) -> list[Block]:
    """The ```python blocks of one markdown text, with the marker on the line above each."""
    lines = text.splitlines()
    found = []
    i = 0
    while i < len(lines):
        if not FENCE_OPEN.match(lines[i]):
            i += 1
            continue
        start = i
        i += 1
        while i < len(lines) and not FENCE_CLOSE.match(lines[i]):
            i += 1
        if i == len(lines):
            raise ValueError(f"{guide}:{start + 1}: a ```python fence that never closes")
        marker, value = None, ""
        above = MARKER.match(lines[start - 1]) if start else None
        if above:
            marker, value = above.group(1), above.group(2).strip()
            if not value:
                what = "the dotted name of the object" if marker == "signature" else "its reason"
                value = f"{guide}:{start + 1}: <!-- {marker}: ... --> needs {what} after the colon"
                marker = "invalid"
        code = textwrap.dedent("\n".join(lines[start + 1:i]))
        found.append(Block(guide, start + 1, code, marker, value))
        i += 1
    return found


def all_blocks() -> list[Block]:
    blocks = []
    for path in GUIDES:
        blocks += blocks_in(path.read_text(), str(path.relative_to(REPO)))
    return blocks


BLOCKS = all_blocks()


def _stderr_tail(stderr) -> str:
    if isinstance(stderr, bytes):
        stderr = stderr.decode(errors="replace")
    return "\n".join((stderr or "").splitlines()[-STDERR_TAIL_LINES:])


def run_block(block: Block, folder: Path) -> None:
    # Blank lines above the code put each line of the script at its line in the guide, so a
    # traceback's "line N" is the guide's line N.
    script = folder / (block.where.replace("/", "_").replace(":", "_") + ".py")
    script.write_text("\n" * block.line + block.code + "\n")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    limit = SLOW_TIME_LIMIT_S if block.marker == "slow" else TIME_LIMIT_S
    try:
        done = subprocess.run([sys.executable, str(script)], cwd=folder, env=env, capture_output=True,
                              text=True, timeout=limit)
    except subprocess.TimeoutExpired as timeout:
        pytest.fail(f"{block.where}: ran past {limit} s; give it a smaller budget or mark it "
                    f"<!-- slow: why --> or <!-- not-run: why -->. stderr tail:\n{_stderr_tail(timeout.stderr)}",
                    pytrace=False)
    if done.returncode != 0:
        pytest.fail(f"{block.where}: exited {done.returncode} (traceback lines are the guide's lines). "
                    f"stderr tail:\n{_stderr_tail(done.stderr)}", pytrace=False)


def _resolve(dotted: str):
    module_name, _, attribute = dotted.rpartition(".")
    return getattr(importlib.import_module(module_name), attribute)


def documented_signature(code: str, name: str) -> inspect.Signature:
    """The parameters written in ``name(...)`` in a signature block, as a real signature."""
    start = re.search(rf"\b{re.escape(name)}\(", code)
    if not start:
        raise AssertionError(f"the block never writes {name}(...)")
    depth, end = 0, None
    for position in range(start.end() - 1, len(code)):
        depth += {"(": 1, ")": -1}.get(code[position], 0)
        if depth == 0:
            end = position
            break
    namespace: dict = {}
    exec(f"def documented({code[start.end():end]}): pass", namespace)  # noqa: S102 (our own guide's text)
    return inspect.signature(namespace["documented"])


def check_signature(block: Block) -> None:
    real = inspect.signature(_resolve(block.marker_value))
    written = documented_signature(block.code, block.marker_value.rpartition(".")[2])

    def shape(signature):
        return [(p.kind, p.name if p.default is not p.empty else None, p.default)
                for p in signature.parameters.values()]

    assert shape(written) == shape(real), (
        f"{block.where}: the guide writes {block.marker_value}{written}, the code has {real}")


@pytest.mark.parametrize("block", [pytest.param(block, id=block.where,
                                                 marks=[pytest.mark.slow] if block.marker == "slow" else [])
                                    for block in BLOCKS])
def test_block_runs(block, tmp_path):
    if block.marker == "invalid":
        pytest.fail(block.marker_value, pytrace=False)
    if block.marker == "not-run":
        pytest.skip(f"{block.where}: {block.marker_value}")
    if block.marker == "signature":
        check_signature(block)
        return
    run_block(block, tmp_path)


def test_the_guides_blocks_are_found():
    guides = {block.guide for block in BLOCKS}
    assert {"README.md", "docs/solvers.md", "docs/ppo.md", "docs/adapters.md"} <= guides
    assert not any(block.guide.startswith(("docs/notebooks", "docs/results")) for block in BLOCKS)


def test_a_not_run_marker_without_a_reason_is_refused(tmp_path):
    text = "intro\n<!-- not-run -->\n```python\nimport torch\n```\n"
    (bare,) = blocks_in(text, "guide.md")
    with pytest.raises(pytest.fail.Exception, match=r"guide.md:3: .*needs its reason"):
        test_block_runs(bare, tmp_path)
    (block,) = blocks_in(text.replace("not-run", "not-run: trains for an hour"), "guide.md")
    assert (block.marker, block.marker_value, block.line, block.code) == ("not-run", "trains for an hour", 3,
                                                                           "import torch")


def test_a_failing_block_fails_with_its_place_and_stderr(tmp_path):
    (block,) = blocks_in("a\nb\n```python\nx = 1\nraise RuntimeError('the reason')\n```\n", "guide.md")
    with pytest.raises(pytest.fail.Exception) as failure:
        run_block(block, tmp_path)
    message = str(failure.value)
    assert message.startswith("guide.md:3: exited 1")
    assert "RuntimeError: the reason" in message and "line 5" in message  # the guide's line of the raise


def test_a_signature_block_that_drifts_from_the_code_fails():
    (block,) = blocks_in("<!-- signature: node_rl.solvers.Event -->\n```python\n"
                         "Event(g, direction=0, terminal=False, scan=128, tol=None)\n```\n", "guide.md")
    with pytest.raises(AssertionError, match=r"guide.md:2: the guide writes node_rl\.solvers\.Event\(g, .*=False"):
        check_signature(block)
