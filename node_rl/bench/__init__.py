"""Every benchmark of node-rl, run by one entry point: ``python -m node_rl.bench`` lists them and
``python -m node_rl.bench NAME [ARGS]`` runs one (``--help`` after the name gives its own options).

The benches measure the product from outside, so they may import from every layer (solvers, the
block, PPO, compare); nothing in the product imports them (an import-linter contract). Each prints
ratios measured side by side in one run: run it alone on the machine. Their reference problems live
here too (``stiff_problems``).
"""
