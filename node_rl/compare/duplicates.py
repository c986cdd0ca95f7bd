"""Two folders holding the same run must count once: ``compare --runs`` over a grid and a copy of it
would otherwise take two copies of one run for two seeds, and narrow every interval.

Runs are the same when they share environment, model, seed and budget and were trained with the same
settings (config.json, less where the run lives and how it ran: folder, threads, progress bar...).
Such copies are counted once, with a warning naming both folders. Two runs that share environment,
model, seed and budget but not their settings are refused: a row would pool different experiments
under one model name.
"""

from __future__ import annotations

from ..ppo.errors import BadRequest
from .records import RunRecord
from .settings import learning_settings


def without_duplicates(records: list[RunRecord], warn) -> list[RunRecord]:
    """``records`` with each run once (the first folder found); ``warn`` gets a line per copy dropped.
    BadRequest for two runs of one environment, model, seed and budget with different settings."""
    kept: dict = {}
    result = []
    for record in records:
        key = (record.env_id, record.model, record.seed, record.steps)
        first = kept.get(key)
        if first is None:
            kept[key] = record
            result.append(record)
            continue
        ours, theirs = learning_settings(first.settings), learning_settings(record.settings)
        if ours != theirs:
            differing = sorted(name for name in ours.keys() | theirs.keys() if ours.get(name) != theirs.get(name))
            shown = ", ".join(f"{name} {ours.get(name)!r} / {theirs.get(name)!r}" for name in differing)
            raise BadRequest(f"{first.path} and {record.path} are both {record.name} at {record.steps:,} steps, but "
                             f"trained with other settings ({shown}): a row would pool two experiments; tabulate "
                             "them apart (--runs with one of them)")
        warn(f"{record.path} is a copy of the run in {first.path} ({record.name}, the same settings): "
             "counted once, from the first")
    return result
