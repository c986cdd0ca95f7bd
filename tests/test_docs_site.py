"""The documentation site (mkdocs.yml, issue 41 item 3): it builds with ``mkdocs build --strict``, the API
reference gives every public name its own entry with the name's real signature, and every image a page shows
is in the site.

The docs' own tests (test_docs_code_blocks.py, test_docs_claims.py) read the same Markdown files the site is
built from; this file holds the built HTML to what the code is.
"""

import html
import importlib
import inspect
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# The packages whose __all__ the API reference covers, name by name.
PUBLIC_PACKAGES = ["node_rl", "node_rl.solvers", "node_rl.adapters", "node_rl.ppo", "node_rl.compare"]
# The names issue 41 listed; each must also be one of those packages' names.
LISTED_NAMES = [
    "node_rl.solve", "node_rl.odeint", "node_rl.odeint_adjoint", "node_rl.odeint_event",
    "node_rl.solvers.register", "node_rl.solvers.info", "node_rl.solvers.available", "node_rl.solvers.Event",
    "node_rl.SolverError",
    "node_rl.LatentODEBlock", "node_rl.adapters.ActorCritic", "node_rl.adapters.action_head",
    "node_rl.adapters.observation_size", "node_rl.adapters.sb3.LatentODEExtractor",
    "node_rl.load_policy", "node_rl.Policy",
    "node_rl.ppo.PPOConfig", "node_rl.ppo.train",
]
_ENTRY = re.compile(r'<h(?P<level>[1-6]) id="(?P<name>[^"]+)" class="doc doc-heading">.*?</h(?P=level)>\s*'
                    r'(?P<signature><div class="doc-signature[^>]*>.*?</div>)?', re.S)
_TAG = re.compile(r"<[^>]+>")
_IMAGE = re.compile(r'<img[^>]*\ssrc="([^"]+)"')


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    built = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)], cwd=REPO,
                           capture_output=True, text=True, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert built.returncode == 0, f"mkdocs build --strict failed:\n{built.stderr[-4000:]}"
    return out


@pytest.fixture(scope="module")
def api_entries(site: Path) -> dict[str, str]:
    """Each entry of the API page: its anchor -> the text of its signature ('' where it shows none). Read once for
    the module, not once per name."""
    page = (site / "api" / "index.html").read_text()
    return {match["name"]: html.unescape(_TAG.sub("", match["signature"] or "")) for match in _ENTRY.finditer(page)}


def public_object(dotted: str):
    module, _, name = dotted.rpartition(".")
    return getattr(importlib.import_module(module), name)


def _built_as_its_bases_are(target) -> bool:
    """A class none of whose node-rl classes writes __init__ (an exception, a TypedDict, an abstract head): the
    reference shows no signature for it, as there is none of node-rl's to show."""
    return inspect.isclass(target) and not any("__init__" in vars(cls) for cls in target.__mro__
                                               if cls.__module__.startswith("node_rl"))


def public_names() -> list[str]:
    """Each name of the public packages' __all__, under the name the reference gives it: the solvers' names that
    node_rl re-exports (solve, SolverError) are entered once, as node_rl's."""
    top = set(importlib.import_module("node_rl").__all__)
    names = []
    for package in PUBLIC_PACKAGES:
        for name in importlib.import_module(package).__all__:
            if name == "__version__":  # a string, read from the installed metadata: nothing to document
                continue
            names.append(f"node_rl.{name}" if package == "node_rl.solvers" and name in top else f"{package}.{name}")
    return sorted(set(names))


def test_the_listed_names_are_public_names():
    assert set(LISTED_NAMES) <= set(public_names()) | {"node_rl.adapters.sb3.LatentODEExtractor"}


@pytest.mark.parametrize("name", sorted(set(public_names()) | set(LISTED_NAMES)))
def test_each_public_name_has_an_entry_with_its_signature(api_entries, name):
    entries = api_entries
    assert name in entries, f"docs/api.md has no entry {name} (the API page has {len(entries)} others)"
    target = public_object(name)
    if not callable(target) or inspect.ismodule(target) or _built_as_its_bases_are(target):
        return  # a constant, a module, or a class without a constructor of its own: its entry is enough
    signature = entries[name]
    parameters = [parameter for parameter in inspect.signature(target).parameters.values()
                  if parameter.kind not in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD)]
    short_name = name.rpartition(".")[2]
    assert signature.lstrip().startswith(short_name + "("), f"{name}'s entry shows no signature: {signature[:200]!r}"
    for parameter in parameters:
        assert re.search(rf"\b{parameter.name}\b", signature), (
            f"{name}'s signature on the site lacks its parameter {parameter.name!r}: {signature!r}")


def test_every_page_of_the_menu_is_built_and_every_image_is_in_the_site(site):
    for page in ("", "solvers", "adapters", "rl", "ppo", "scale-out", "results", "architecture", "api", "changelog",
                 "notebooks/solver_comparison", "notebooks/stiff_solvers", "notebooks/node_ppo"):
        assert (site / page / "index.html").is_file(), f"the site has no page {page or 'home'}"
    pages = sorted(site.rglob("*.html"))
    missing = []
    for page in pages:
        for source in _IMAGE.findall(page.read_text()):
            if source.startswith("data:"):  # a notebook's output, embedded
                continue
            if not (page.parent / html.unescape(source)).resolve().is_file():
                missing.append(f"{page.relative_to(site)}: {source}")
    assert not missing, "images the pages show but the site lacks:\n" + "\n".join(missing)
    results = (site / "results" / "index.html").read_text()
    assert len(_IMAGE.findall(results)) >= 12, "the results page shows fewer plots than its six tasks' curves"


def test_the_home_page_is_the_readme_with_its_links_into_the_site(site):
    home = (site / "index.html").read_text()
    assert "Quick start" in home
    assert 'href="docs/' not in home, "the README's docs/ links were not rewritten for the site"
    assert 'href="solvers/' in home
