"""Does the paper-budget grid train as the 1M-step runs do? One seed's first 1M steps of updates, side by side.

    python docs/results/paper_budget_early_updates.py HalfCheetah-v5 [--seed 1] [--window 100000]

The grid's runs (results/paper-budget) and the 1M-step runs of the tables above them (results/table1) share
every setting but their budget, and PPO anneals its learning rate linearly to zero over the budget. Over a 15M
run's first steps its learning rate stays near 3e-4 while a 1M run's falls, so the two should update alike at
first and part as the learning rates do. A grid run that updated differently from the start would point to a
difference in the training itself.

For each model it prints, as Markdown, per window of steps over the first 1M: the grid run's mean learning rate
over the 1M run's of the same seed number, each run's mean approximate KL and entropy over its updates in the
window, and the range of the 1M runs' three seeds (how far seeds alone spread). A window a record holds only part
of reads "not recorded". It reads the grid run's record/updates chunks and the 1M runs' committed TensorBoard
events (the 1M runs were trained from an older commit, so a pair shares a seed number, not bits); it trains
nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the one-seed reading beside it, however this is loaded
import paper_budget_reading as one_seed  # noqa: E402

from node_rl.compare.curve_chunks import events_of, recorded  # noqa: E402
from node_rl.ppo import PPOConfig  # noqa: E402
from node_rl.ppo.run_files import read_json_object  # noqa: E402

TABLE1 = one_seed.REPO / "results" / "table1"
SEEDS = (1, 2, 3)
SPAN = 1_000_000  # the 1M runs' budget: where they stop
DIAGNOSTICS = {"approx_kl": 4, "entropy": 2}  # their digits


class Run:
    """One run's updates: their steps, learning rates and diagnostics."""

    def __init__(self, folder: Path, diagnostics: dict[str, tuple[np.ndarray, np.ndarray]]):
        if not (folder / "config.json").is_file():
            raise SystemExit(f"no run to compare at {folder} (a run folder holds config.json)")
        self.config = PPOConfig.from_saved(read_json_object(folder / "config.json"), str(folder / "config.json"))
        self.steps = diagnostics["approx_kl"][0]
        self.diagnostics = {name: values for name, (_, values) in diagnostics.items()}

    def window(self, low: int, high: int):
        """The mask of its updates in ``(low, high]``, or None where its record holds only part of them."""
        return one_seed.whole_interval(self.steps, low, high, self.config.batch_size)

    def learning_rates(self, mask: np.ndarray) -> np.ndarray:
        """As the PPO loop set them: the update logged at step ``(i + 1) * batch`` is update ``i``."""
        return np.array([self.config.learning_rate_at(int(step) // self.config.batch_size - 1)
                         for step in self.steps[mask]])


def one_m_run(folder: Path) -> Run:
    """A 1M run, from its event files (its folder has no record chunks)."""
    logged = events_of(folder, ("losses/approx_kl", "losses/entropy")) if folder.is_dir() else {}
    return Run(folder, {"approx_kl": logged.get("losses/approx_kl"), "entropy": logged.get("losses/entropy")})


def grid_run(folder: Path) -> Run:
    """A grid run, from its committed record/updates chunks (step, approx_kl, clipfrac, entropy)."""
    table = recorded(folder, "updates") if folder.is_dir() else np.zeros((0, 4))
    return Run(folder, {"approx_kl": (table[:, 0], table[:, 1]), "entropy": (table[:, 0], table[:, 3])})


def _mean(run: Run, name: str, low: int, high: int):
    mask = run.window(low, high)
    return None if mask is None else float(run.diagnostics[name][mask].mean())


def _seeds_range(runs: list[Run], name: str, low: int, high: int, digits: int) -> str:
    means = [_mean(run, name, low, high) for run in runs]
    if any(mean is None for mean in means):
        return "not recorded"
    return f"{min(means):.{digits}f} to {max(means):.{digits}f}"


def comparison(env_id: str, seed: int, window: int, grid: Path = one_seed.GRID, table1: Path = TABLE1) -> str:
    """The Markdown table for one task and seed: one row per model and window."""
    header = ["model", "steps", "learning rate, 15M run / 1M run"]
    for name in DIAGNOSTICS:
        header += [f"{name}, 1M run", f"{name}, 15M run", f"{name}, the 1M runs' seeds"]
    lines = ["| " + " | ".join(header) + " |", "|---|---|" + "---:|" * (len(header) - 2)]
    for model in one_seed.MODELS:
        grid_one = grid_run(grid / env_id / model / f"seed-{seed}")
        one_m = {s: one_m_run(table1 / env_id / model / f"seed-{s}") for s in SEEDS}
        for low in range(0, SPAN, window):
            high = min(low + window, SPAN)
            masks = (grid_one.window(low, high), one_m[seed].window(low, high))
            ratio = None if any(mask is None for mask in masks) else (float(grid_one.learning_rates(masks[0]).mean())
                                                / float(one_m[seed].learning_rates(masks[1]).mean()))
            cells = [one_seed.number_cell(ratio, 2, "not recorded")]
            for name, digits in DIAGNOSTICS.items():
                cells += [one_seed.number_cell(_mean(run, name, low, high), digits, "not recorded")
                          for run in (one_m[seed], grid_one)]
                cells.append(_seeds_range(list(one_m.values()), name, low, high, digits))
            lines.append(f"| {model} | {low / 1e6:g}-{high / 1e6:g}M | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_id", choices=tuple(one_seed.PAPER))
    parser.add_argument("--seed", type=int, default=1, choices=SEEDS)
    parser.add_argument("--window", type=int, default=100_000, help="steps per row (default 100000)")
    args = parser.parse_args(argv)
    if not 0 < args.window <= SPAN:
        parser.error(f"--window must be between 1 and {SPAN:,} steps, got {args.window:,}")
    sys.stdout.write(comparison(args.env_id, args.seed, args.window))
    return 0


if __name__ == "__main__":
    sys.exit(main())
