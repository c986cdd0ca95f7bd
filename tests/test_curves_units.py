"""curves.png's step axis (issue 30, item 6): its unit suits the runs' length, and its label says which."""

from pathlib import Path

import numpy as np
import pytest

from node_rl.compare import curves
from node_rl.compare.run_records import RunRecord


@pytest.mark.parametrize("last_step, divisor, label", [
    (4_096, 1.0, "environment steps"),
    (9_999, 1.0, "environment steps"),
    (10_000, 1e3, "environment steps (thousands)"),
    (500_000, 1e3, "environment steps (thousands)"),
    (999_999, 1e3, "environment steps (thousands)"),
    (1_000_000, 1e6, "environment steps (millions)"),
    (15_000_000, 1e6, "environment steps (millions)"),
])
def test_the_unit_follows_the_run_length(last_step, divisor, label):
    assert curves.step_unit(last_step) == (divisor, label)


def record(env_id: str, model: str, seed: int, steps: int) -> RunRecord:
    return RunRecord(path=Path(f"{env_id}-{model}-{seed}-{steps}"), env_id=env_id, model=model, seed=seed,
                     steps=steps, final_return=0.0, final_ep_len=0.0, elapsed_s=1.0, eval_return=0.0)


def test_each_panel_labels_and_scales_its_steps(monkeypatch):
    """A 4,096-step panel in steps and a 2M-step one in millions, in the figure curves.png is saved from."""
    def series(path, tag):  # one episode every 64 steps up to the run's budget, as its events would give
        steps = int(str(path).rsplit("-", 1)[1])
        ends = np.arange(64, steps + 1, 64, dtype=float)
        return ends, np.sin(ends)
    monkeypatch.setattr(curves, "episode_series", series)
    records = [record("CartPole-v1", "ppo", seed, 4_096) for seed in (1, 2)]
    records += [record("Humanoid-v5", "ppo", 1, 2_000_000)]
    figure = curves.figure_of(records, "charts/episodic_return", "return")
    small, large = figure.axes
    assert (small.get_title(), small.get_xlabel()) == ("CartPole-v1", "environment steps")
    assert (large.get_title(), large.get_xlabel()) == ("Humanoid-v5", "environment steps (millions)")
    assert small.lines[0].get_xdata().max() == 4_096  # drawn in steps, not 0.004 million
    assert large.lines[0].get_xdata().max() == pytest.approx(2.0)
    import matplotlib.pyplot as plt
    plt.close(figure)
