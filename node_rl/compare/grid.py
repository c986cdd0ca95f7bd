"""Training a comparison grid: the runs that ``plan.py`` planned and found missing, handed to a pool
(``pools.py``: here, ``--jobs`` processes, a Ray cluster) by ``scheduler.py``, which retries those whose
worker died.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from ..ppo import TrainingStopped
from .plan import GridResult, plan_grid
from .pools import InlinePool
from .scheduler import Scheduler


def train_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None, progress: bool = True,
               overrides: Optional[dict] = None, log=print, make_pool=None, retries: int = 2) -> GridResult:
    """Trains every missing run of the grid in the pool that ``make_pool()`` gives (called once the grid
    is checked, so that a typo is refused before a cluster is joined; default: one run after another,
    here), retrying up to ``retries`` times a run whose worker died. A run that fails for its own reason
    is reported in the result and the rest go on. BadRequest, before anything trains, for a grid with a
    run that could not be trained."""
    runs = plan_grid(env_ids, models, seeds, out, total_timesteps, progress, overrides)
    return Scheduler(runs, InlinePool() if make_pool is None else make_pool(), retries, log).run()


def run_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None, progress: bool = True,
             overrides: Optional[dict] = None, log=print, make_pool=None, retries: int = 2) -> list[Path]:
    """``train_grid`` for a caller that wants the run folders, in grid order: TrainingStopped, once the
    rest of the grid is done, when a run failed or a stop request ended the grid."""
    result = train_grid(env_ids, models, seeds, out, total_timesteps, progress, overrides, log, make_pool, retries)
    if result.failed:
        raise TrainingStopped("; ".join(f"{run.cell} failed: {reason}" for run, reason in result.failed.items()))
    if result.interrupted:
        raise TrainingStopped("the grid was stopped before every run finished; run it again to resume")
    return [run.folder for run in result.finished]

