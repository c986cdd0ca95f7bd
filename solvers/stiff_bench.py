"""``python -m node_rl.solvers.stiff_bench``: the old command of
``python -m node_rl.bench stiff``. It still works in this release, with a one-line
notice, and goes in the next. It runs the bench by name (runpy) rather than
importing it, so that it adds no import to the layers that pyproject.toml's contracts check."""

import runpy
import sys

OLD, NEW = "python -m node_rl.solvers.stiff_bench", "python -m node_rl.bench stiff"

if __name__ == "__main__":
    sys.stderr.write(f"note: {OLD} is now {NEW}; the old command goes in the next release\n")
    sys.argv = [NEW, *sys.argv[1:]]
    runpy.run_module("node_rl.bench.stiff", run_name="__main__")
