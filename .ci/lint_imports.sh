#!/usr/bin/env bash
# The layering contracts of pyproject.toml ([tool.importlinter]), checked with import-linter.
#
# import-linter (grimp) reads a package from its folder on disk, and node_rl.solvers and node_rl.adapters
# live at the repository root (setuptools package-dir, docs/architecture.md), where it cannot see them.
# So the installed layout is copied into a scratch folder first (a copy takes a moment) and
# the contracts are checked there. Exits non-zero when a contract is broken, naming the imports.
set -euo pipefail
cd "$(dirname "$0")/.."
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
cp -r node_rl "$scratch/node_rl"
cp -r solvers "$scratch/node_rl/solvers"
cp -r adapters "$scratch/node_rl/adapters"
config="$PWD/pyproject.toml"
cd "$scratch"  # lint-imports puts the working folder first on the path: there, node_rl is the copy
PYTHONPATH="$scratch" lint-imports "$config" --no-cache
