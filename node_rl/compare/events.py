"""A run's scalars as its TensorBoard event files hold them: ``event_series(folder, tag)``.

The files are read as TensorBoard would, with one difference: only the current run's. Each
resumed session's file opens with a "restart from step s" marker (purge_step), which hides what
earlier sessions logged from step s on; a file without one starts a run from scratch, so files
older than the newest such file are left over from an earlier run in the same folder (one that
failed before its first checkpoint) and are skipped.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..ppo.run_files import regular_file_at

EVENT_FILES = "events.out.tfevents.*"
HEADER_EVENTS = 4  # a writer's first events: its file version, and the restart marker of a resumed session


def _opening(path: Path) -> tuple[Optional[float], Optional[int]]:
    """``(wall time of the file's first event, step its session resumed from, or None for a fresh start)``."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.compat.proto.event_pb2 import SessionLog
    first_time, resumed_from = None, None
    for index, event in enumerate(LegacyEventFileLoader(str(path)).Load()):
        first_time = event.wall_time if first_time is None else first_time
        if event.HasField("session_log") and event.session_log.status == SessionLog.START:
            resumed_from = event.step
        if index + 1 >= HEADER_EVENTS or event.HasField("summary"):
            break
    return first_time, resumed_from


def event_series(folder: Path, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of one scalar tag of a run, from its current run's event files only."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    files = [(*_opening(path), path) for path in Path(folder).glob(EVENT_FILES)
             if regular_file_at(path)]  # a link or a FIFO refused: TensorBoard's reader would follow or block
    files = sorted((f for f in files if f[0] is not None), key=lambda f: (f[0], f[2].name))  # empty files: none
    events: list = []
    for _, resumed_from, path in files:
        accumulator = EventAccumulator(str(path), size_guidance={"scalars": 0})
        accumulator.Reload()
        logged = accumulator.Scalars(tag) if tag in accumulator.Tags()["scalars"] else []
        # A fresh start drops everything before it; a resumed session what came after its checkpoint.
        events = logged if resumed_from is None else [e for e in events if e.step < resumed_from] + logged
    return np.array([e.step for e in events], np.float64), np.array([e.value for e in events], np.float64)
