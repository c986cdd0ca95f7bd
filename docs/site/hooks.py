"""mkdocs hooks (mkdocs.yml, ``hooks:``): the home page, the changelog page, and the sources of the API reference.

The README and the CHANGELOG stay where GitHub and pip show them, at the repository root, and are read from
there at build time, so that neither is kept twice. The README links into docs/ from the root
(``docs/solvers.md``); on the site those pages sit beside the home page, so its links lose that prefix.

The API reference (mkdocstrings) reads the code with griffe, which finds a package by its folders. node_rl's
are not one tree: pyproject.toml's package-dir maps solvers/ and adapters/ into node_rl, and only the
installer knows it. So the build lays out ``build/api-sources/node_rl`` as it installs, following that
mapping, and griffe reads the code from there: the top-level package's own files are copied (griffe resolves a
linked file to its real folder, and would list that folder's subpackages), its subpackages are linked.
"""

import re
import shutil
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pyproject.toml's requires-python is 3.10; the docs extra brings tomli there
    import tomli as tomllib

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

REPOSITORY = Path(__file__).resolve().parents[2]
# site page -> the file at the repository root it is built from
ROOT_PAGES = {"index.md": "README.md", "changelog.md": "CHANGELOG.md"}
API_SOURCES = REPOSITORY / "build" / "api-sources"  # mkdocs.yml's mkdocstrings `paths`
_INTO_DOCS = re.compile(r"\]\(docs/")


@event_priority(100)  # before mkdocstrings' own on_config, which keeps only the search paths that exist then
def on_config(config):
    lay_out_installed_tree(API_SOURCES)
    return config


def on_files(files, config):
    for page, source in ROOT_PAGES.items():
        files.append(File.generated(config, page, abs_src_path=str(REPOSITORY / source)))
    return files


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "index.md":
        return _INTO_DOCS.sub("](", markdown)
    return markdown


def lay_out_installed_tree(target: Path) -> None:
    """Links each package of pyproject.toml's package-dir at the place it installs to, under ``target``."""
    with open(REPOSITORY / "pyproject.toml", "rb") as file:
        package_dir = tomllib.load(file)["tool"]["setuptools"]["package-dir"]
    shutil.rmtree(target, ignore_errors=True)
    for package, folder in sorted(package_dir.items()):  # parents before the packages mapped inside them
        installed = target.joinpath(*package.split("."))
        if installed.exists():  # already reached through its parent's link, in the same place as in the checkout
            continue
        if "." not in package:  # a top-level package: a real folder, so that mapped subpackages can join it
            installed.mkdir(parents=True)
            for entry in (REPOSITORY / folder).iterdir():
                if entry.is_dir():
                    (installed / entry.name).symlink_to(entry, target_is_directory=True)
                else:
                    shutil.copy2(entry, installed / entry.name)
        else:
            installed.symlink_to(REPOSITORY / folder, target_is_directory=True)
