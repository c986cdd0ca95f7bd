"""Puts the tables that compare wrote under docs/results/ into docs/results.md, so its figures are never typed.

Each block of docs/results.md between ``<!-- compare: PATH -->`` and ``<!-- end -->`` is replaced by the
file PATH (relative to docs/results/), or by a line saying it is not tabulated yet. Run by tabulate.sh.
"""

import re
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent
GUIDE = RESULTS.parent / "results.md"
BLOCK = re.compile(r"(<!-- compare: (\S+) -->\n).*?(<!-- end -->)", re.S)


def _table(match: re.Match) -> str:
    path = RESULTS / match.group(2)
    text = path.read_text() if path.is_file() else f"(not tabulated yet: no {match.group(2)})\n"
    return match.group(1) + text + match.group(3)


def main() -> int:
    text = GUIDE.read_text()
    spliced, count = BLOCK.subn(_table, text)
    GUIDE.write_text(spliced)
    print(f"{GUIDE}: {count} tables spliced in")
    return 0


if __name__ == "__main__":
    sys.exit(main())
