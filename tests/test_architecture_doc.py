"""docs/architecture.md names only paths that exist: each path with a folder in it, from the repository root
(or from solvers/, where the page is describing solvers/'s subpackages), and each bare file name as a file of
the package; the tree of layers names only real folders and files."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "architecture.md"
PACKAGE_FILES = {path.name for part in ("node_rl", "solvers", "adapters") for path in (REPO / part).rglob("*.py")}


def named_paths(text: str) -> list[str]:
    tokens = re.findall(r"`([^`\s]+)`", text)
    return [token.rstrip(",.") for token in tokens if "/" in token or token.endswith(".py")]


def tree_paths(text: str) -> list[str]:
    tree = text.split("```")[1]
    paths = []
    for line in tree.splitlines()[1:]:
        first = line.split("  ")[0].strip()
        paths += [part.strip() for part in first.split(",") if part.strip()]
    return paths


def exists(path: str, folder: str = "") -> bool:
    path = path.rstrip("/")
    if "/" not in path:
        return path in PACKAGE_FILES or (REPO / path).exists() or (REPO / folder / path).exists()
    return (REPO / path).exists() or (REPO / "solvers" / path).exists() or (REPO / folder / path).exists()


def test_every_path_the_page_names_exists():
    text = PAGE.read_text()
    paths = named_paths(text)
    assert len(paths) > 40, paths  # the page names the layers' files, not a handful
    missing = [path for path in paths if not exists(path)]
    assert not missing, missing


def test_the_tree_of_layers_names_real_folders_and_files():
    paths = tree_paths(PAGE.read_text())
    assert "solvers/" in paths and "node_rl/bench/" in paths, paths
    missing = [path for path in paths if not exists(path, "node_rl")]
    assert not missing, missing


def test_a_missing_path_is_caught():
    assert not exists("solvers/explicit/no_such_module.py") and not exists("no_such_module.py")
