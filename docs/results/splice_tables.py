"""Puts what compare wrote under docs/results/ into docs/results.md, so that its figures are never typed.

Each block of docs/results.md between ``<!-- compare: FOLDER -->`` and ``<!-- end -->`` is replaced by
FOLDER's tables (``table.md``, or ``aggregates.md`` for the folder of all tasks) and links to its plots
(FOLDER is relative to docs/results/); a folder not tabulated yet gets a line saying so. Run by tabulate.sh.
"""

import re
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent
GUIDE = RESULTS.parent / "results.md"
BLOCK = re.compile(r"(<!-- compare: (\S+) -->\n).*?(<!-- end -->)", re.S)
PLOTS = {"curves.png": "returns", "ep_len.png": "episode lengths", "nfe.png": "NFE per forward pass",
         "performance_profile.png": "performance profiles", "sample_efficiency.png": "sample efficiency"}


def block(folder: str) -> str:
    path = RESULTS / folder
    tables = [path / name for name in ("table.md", "aggregates.md") if (path / name).is_file()]
    if folder != "all":
        tables = tables[:1]  # a task's own aggregates only repeat its table
    if not tables:
        return "(not tabulated yet: no runs of this task have finished)\n"
    plots = [f"![{folder}: {what}](results/{folder}/{name})" for name, what in PLOTS.items()
             if (path / name).is_file() and (folder == "all") == (name in ("performance_profile.png",
                                                                            "sample_efficiency.png"))]
    return "\n".join(table.read_text() for table in tables) + "\n" + "\n".join(plots) + "\n"


def main() -> int:
    text = GUIDE.read_text()
    spliced, count = BLOCK.subn(lambda m: m.group(1) + block(m.group(2)) + m.group(3), text)
    GUIDE.write_text(spliced)
    print(f"{GUIDE}: {count} blocks spliced in")
    return 0


if __name__ == "__main__":
    sys.exit(main())
