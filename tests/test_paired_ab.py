"""docs/results/paired_ab.py pairs the solves of two checkouts; against itself it finds the same counts."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_ab_script_pairs_a_checkout_with_itself_and_prints_the_counts_and_ratio():
    done = subprocess.run([sys.executable, str(REPO / "docs/results/paired_ab.py"), str(REPO), str(REPO), "--rounds",
                           "2", "--only", "Robertson [0, 1e5] | radau5 + jac"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    (line,) = done.stdout.splitlines()
    assert line.startswith("Robertson [0, 1e5] | radau5 + jac") and "counts 188 4 1532 (the same)" in line
    assert "median of 2 pairs" in line


def test_its_explicit_suite_pairs_the_adaptive_explicit_cases():
    done = subprocess.run([sys.executable, str(REPO / "docs/results/paired_ab.py"), str(REPO), str(REPO), "--rounds",
                           "2", "--suite", "explicit", "--only", "(d)"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    per_row, shared = done.stdout.splitlines()
    assert per_row.startswith("(d) per-row dopri5, 256 rows") and shared.startswith("(d) shared-step dopri5, 256 rows")
    # Per-row steps cost fewer evaluations in all than one shared step for the 256 rows (the bench's row (d)).
    evaluations = [int(line.split("counts ")[1].split()[2]) for line in (per_row, shared)]
    assert evaluations[0] < evaluations[1] * 256
