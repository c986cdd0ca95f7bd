"""Does the paper-budget grid train as the 1M-step runs do? One seed's first 1M steps of updates, side by side.

    python docs/results/paper_budget_early_updates.py HalfCheetah-v5 [--seed 1] [--window 100000]

The grid's runs (results/paper-budget) and the 1M-step runs of the tables above them (results/table1) share
every setting but their budget, and PPO anneals its learning rate linearly to zero over the budget. Over a 15M
run's first steps its learning rate stays near 3e-4 while a 1M run's falls, so the two should update alike at
first and part as the learning rates do. A grid run that updated differently from the start would point to a
difference in the training itself.

For each model it prints, as Markdown, per window of steps over the first 1M: the grid run's mean learning rate
over the 1M run's, and each run's mean approximate KL and entropy over its updates in the window. It reads the
grid run's record/updates chunks and the 1M run's committed TensorBoard events (the 1M runs were trained from an
older commit, so a pair shares a seed number, not bits); it trains nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from node_rl.compare.curve_chunks import events_of, recorded
from node_rl.ppo.run_files import read_json_object

REPO = Path(__file__).resolve().parents[2]
GRID = REPO / "results" / "paper-budget"
TABLE1 = REPO / "results" / "table1"
MODELS = ("ppo", "node-rk4")
SPAN = 1_000_000  # the 1M runs' budget: where they stop


def learning_rates(config: dict, steps: np.ndarray) -> np.ndarray:
    """The learning rate of the update logged at each step, as the PPO loop sets it: the update that ends at
    step ``(i + 1) * batch`` trains at ``(1 - i / updates) * learning_rate``."""
    batch = config["num_envs"] * config["num_steps"]
    if not config.get("anneal_lr", True):
        return np.full(len(steps), float(config["learning_rate"]))
    return (1.0 - (steps / batch - 1) / (config["total_timesteps"] // batch)) * config["learning_rate"]


def one_m_run_updates(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{diagnostic: (steps, values)}`` of a 1M run from its event files (its folder has no record chunks)."""
    logged = events_of(folder, ("losses/approx_kl", "losses/entropy"))
    return {"approx_kl": logged["losses/approx_kl"], "entropy": logged["losses/entropy"]}


def grid_run_updates(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{diagnostic: (steps, values)}`` of a grid run from its committed record/updates chunks."""
    table = recorded(folder, "updates")  # step, approx_kl, clipfrac, entropy
    return {"approx_kl": (table[:, 0], table[:, 1]), "entropy": (table[:, 0], table[:, 3])}


def _mean_in(steps: np.ndarray, values: np.ndarray, low: int, high: int):
    inside = (steps > low) & (steps <= high)
    return float(values[inside].mean()) if inside.any() else None


def _cell(value, digits: str) -> str:
    return "not recorded" if value is None else format(value, digits)


def comparison(env_id: str, seed: int, window: int, grid: Path = GRID, table1: Path = TABLE1) -> str:
    """The Markdown table for one task and seed: one row per model and window."""
    lines = ["| model | steps | learning rate, 15M run / 1M run | approx_kl, 1M run | approx_kl, 15M run "
             "| entropy, 1M run | entropy, 15M run |", "|---|---|---:|---:|---:|---:|---:|"]
    for model in MODELS:
        folders = {"1M": table1 / env_id / model / f"seed-{seed}", "15M": grid / env_id / model / f"seed-{seed}"}
        missing = [str(folder) for folder in folders.values() if not (folder / "config.json").is_file()]
        if missing:
            raise SystemExit(f"no run to compare at {', '.join(missing)} (a run folder holds config.json)")
        configs = {name: read_json_object(folder / "config.json") for name, folder in folders.items()}
        updates = {"1M": one_m_run_updates(folders["1M"]), "15M": grid_run_updates(folders["15M"])}
        for low in range(0, SPAN, window):
            high = min(low + window, SPAN)
            rates = {}
            for name in folders:
                steps = updates[name]["approx_kl"][0]
                steps = steps[(steps > low) & (steps <= high)]
                rates[name] = float(learning_rates(configs[name], steps).mean()) if len(steps) else None
            ratio = None if None in rates.values() else rates["15M"] / rates["1M"]
            cells = [_cell(ratio, ".2f")]
            for diagnostic, digits in (("approx_kl", ".4f"), ("entropy", ".2f")):
                cells += [_cell(_mean_in(*updates[name][diagnostic], low, high), digits) for name in ("1M", "15M")]
            lines.append(f"| {model} | {low / 1e6:g}-{high / 1e6:g}M | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_id", choices=sorted(path.name for path in GRID.iterdir() if path.is_dir()))
    parser.add_argument("--seed", type=int, default=1, choices=(1, 2, 3))
    parser.add_argument("--window", type=int, default=100_000, help="steps per row (default 100000)")
    args = parser.parse_args(argv)
    if not 0 < args.window <= SPAN:
        parser.error(f"--window must be between 1 and {SPAN:,} steps, got {args.window:,}")
    sys.stdout.write(comparison(args.env_id, args.seed, args.window))
    return 0


if __name__ == "__main__":
    sys.exit(main())
