"""The bootstrap's results, cached against their inputs in the output folder (``bootstrap_cache.json``), as
the evaluations are cached beside their runs: ``compare --runs`` over the same finished runs computes each
interval once.

An entry's key is a hash of everything its result depends on: the statistic (and ``VERSION``, raised when
one's definition changes), the scores' exact bits and shape, the number of resamples and the seed. Any new
run, changed return or other ``--bootstrap-resamples`` is another key, so a stale entry can never be
read; entries that the last call did not use are dropped when the cache is written back. A cache that
cannot be read is ignored (and rewritten); one that cannot be written leaves the results uncached.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
from pathlib import Path
from typing import Optional

import numpy as np

from ..ppo.outcomes import BadRequest
from ..ppo.run_files import read_json_object, write_text

FILE = "bootstrap_cache.json"
VERSION = 1


class _Cache:
    def __init__(self, path: Path):
        self.path = path
        try:
            entries = read_json_object(path).get("entries")
        except BadRequest:  # none yet, or not a cache (a link, a FIFO, garbage, nesting too deep): start afresh
            entries = None
        self.entries = entries if isinstance(entries, dict) else {}
        self.used: dict = {}

    def save(self) -> None:
        try:
            write_text(self.path, json.dumps({"version": VERSION, "entries": self.used}))
        except OSError:  # a read-only --out: the results are still right, only not cached
            pass


_active: contextvars.ContextVar[Optional[_Cache]] = contextvars.ContextVar("bootstrap_cache", default=None)


@contextlib.contextmanager
def kept_in(folder: Path):
    """Within the block, bootstrap results are read from and written to ``folder``'s cache."""
    cache = _Cache(Path(folder) / FILE)
    token = _active.set(cache)
    try:
        yield
    finally:
        _active.reset(token)
    cache.save()


def _key(name: str, arrays, reps: int, seed: int) -> str:
    digest = hashlib.sha256(f"{VERSION}|{name}|{reps}|{seed}".encode())
    for array in arrays:
        array = np.ascontiguousarray(array, np.float64)
        digest.update(repr(array.shape).encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def _decoded(entry) -> Optional[tuple[np.ndarray, np.ndarray]]:
    try:
        points, intervals = np.asarray(entry["points"], np.float64), np.asarray(entry["intervals"], np.float64)
    except (KeyError, TypeError, ValueError):
        return None
    return (points, intervals) if intervals.shape == (2, *points.shape) else None


def lookup(name: str, arrays, reps: int, seed: int, compute):
    """``compute()``'s (points, intervals), from the active cache when it holds them for these inputs."""
    cache = _active.get()
    if cache is None:
        return compute()
    key = _key(name, arrays, reps, seed)
    found = _decoded(cache.entries.get(key)) if key in cache.entries else None
    if found is None:
        found = compute()
    cache.used[key] = {"points": found[0].tolist(), "intervals": found[1].tolist()}  # floats round-trip exactly
    return found
