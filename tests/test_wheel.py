"""The wheel, checked from outside the repository: built with ``python -m build``, it holds every module of
node_rl/, solvers/ and adapters/ under its installed name, and installed without ``-e`` into a fresh venv (torch
first, as the README says) it imports, solves, trains, evaluates, tabulates and lists its benchmarks from a folder
that is not the checkout, and ``mypy --strict`` finds the public API typed there (tests/typing/public_api.py).

Marked ``wheel``: the default run leaves it out (it builds, makes a venv and installs the dependencies, some
minutes); ``.ci/run`` runs it, and ``python -m pytest -m wheel`` runs it here.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.wheel

REPO = Path(__file__).resolve().parents[1]
# Where each source tree installs: solvers/ and adapters/ live at the root and install inside node_rl.
INSTALLED_AS = {"node_rl": "node_rl", "solvers": "node_rl/solvers", "adapters": "node_rl/adapters"}
CHECKS = Path(__file__).with_name("wheel_checks.py")
TYPING_CHECK = Path(__file__).parent / "typing" / "public_api.py"


def expected_modules(repo: Path) -> set[str]:
    """Every .py file of the three source trees, named as the wheel must hold it."""
    names = set()
    for tree, installed in INSTALLED_AS.items():
        for path in (repo / tree).rglob("*.py"):
            if "__pycache__" not in path.parts:
                names.add(f"{installed}/{path.relative_to(repo / tree).as_posix()}")
    return names


def missing_from(wheel_names, repo: Path) -> list[str]:
    """The modules of the checkout that a wheel holding ``wheel_names`` lacks, sorted."""
    return sorted(expected_modules(repo) - set(wheel_names))


def test_the_check_names_a_file_that_a_wheel_lacks():
    everything = expected_modules(REPO)
    assert "node_rl/solvers/explicit/adaptive_rk.py" in everything and "node_rl/adapters/spaces.py" in everything
    without_explicit = [name for name in everything if not name.startswith("node_rl/solvers/explicit/")]
    assert "node_rl/solvers/explicit/adaptive_rk.py" in missing_from(without_explicit, REPO)
    assert missing_from(everything, REPO) == []


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """The wheel ``python -m build`` makes of the checkout (with its sdist), built from a copy of its source: setuptools
    copies into the wheel whatever an earlier build left in the tree's build/, a package since left off included."""
    source, dist = tmp_path_factory.mktemp("source") / "node-rl", tmp_path_factory.mktemp("dist")
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(".git", ".venv", "build", "dist", "results", "runs",
                                                                 "*.egg-info", "__pycache__", ".pytest_cache", ".cache",
                                                                 ".hypothesis"))
    _run([sys.executable, "-m", "build", "--wheel", "--sdist", "--outdir", str(dist), str(source)])
    (wheel,) = dist.glob("node_rl-*.whl")
    assert list(dist.glob("node_rl-*.tar.gz")), "python -m build made no sdist"
    return wheel


@pytest.fixture(scope="module")
def installed(built, tmp_path_factory) -> tuple[Path, Path]:
    """``(the fresh venv's python, a folder outside the checkout)``, the wheel installed without ``-e``."""
    work = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "venv", str(work / "venv")])
    python = work / "venv" / "bin" / "python"
    # torch first and pinned, as the README says, so that pip does not pick its own build of it.
    _run([str(python), "-m", "pip", "install", "--quiet", f"torch=={torch.__version__.split('+')[0]}"])
    _run([str(python), "-m", "pip", "install", "--quiet", str(built)])
    outside = work / "outside"
    outside.mkdir()
    return python, outside


def test_the_wheel_holds_every_module_under_its_installed_name(built):
    with zipfile.ZipFile(built) as archive:
        names = archive.namelist()
    missing = missing_from(names, REPO)
    assert not missing, f"the wheel lacks {len(missing)} modules of the checkout: {', '.join(missing)}"
    assert "node_rl/py.typed" in names, "the wheel lacks node_rl/py.typed: a type checker would not read its types"


def test_the_installed_wheel_imports_solves_trains_evaluates_and_tabulates_outside_the_checkout(installed):
    python, outside = installed
    done = subprocess.run([str(python), str(CHECKS), str(REPO)], cwd=outside, capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    assert "all checks passed" in done.stdout, done.stdout[-4000:]


# The installed modules whose overloads and typed results a user's checker reads: mypy checks each overload
# against its implementation only where it checks the module itself, which it never does for a user's imports.
TYPED_RESULTS = ["node_rl.solvers.solve", "node_rl.solvers.torchdiffeq_api.odeint", "node_rl.ppo.outcomes"]


def test_the_public_api_type_checks_as_the_docs_use_it(installed):
    """``mypy --strict`` on tests/typing/public_api.py, outside the checkout, against the installed wheel: what a
    user's checker sees of node-rl (without py.typed it would refuse to read the package at all). First the
    overloads themselves, checked against the bodies they describe."""
    python, outside = installed
    _run([str(python), "-m", "pip", "install", "--quiet", "mypy>=1.10"])
    user_code = outside / "public_api.py"
    shutil.copyfile(TYPING_CHECK, user_code)
    for check in (["--follow-imports=silent", *[part for module in TYPED_RESULTS for part in ("-m", module)]],
                  ["--strict", user_code.name]):
        done = subprocess.run([str(python), "-m", "mypy", *check], cwd=outside, capture_output=True, text=True,
                              timeout=900)
        assert done.returncode == 0 and "Success" in done.stdout, (
            f"mypy {' '.join(check)}:\n{done.stdout[-4000:]}{done.stderr[-2000:]}")


def _run(command: list[str]) -> None:
    done = subprocess.run(command, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, f"{' '.join(command)}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
