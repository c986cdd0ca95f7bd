"""A run's learning curve as compact chunks that git keeps, so that a long grid outlives its event files.

A 15M-step MuJoCo run's TensorBoard file grows to about 25 MB, and committing it at every session
would store each version again. So a run folder may hold ``record/``: CSV chunks of what compare's
tables and plots read, each chunk the rows logged since the previous one and named by its step range:

    record/episodes-<first step>-<last step>.csv   step,return,length   (one row per finished episode)
    record/nfe-<first step>-<last step>.csv        step,nfe             (one row per update; NODE runs)
    record/updates-<first step>-<last step>.csv    step,approx_kl,clipfrac,entropy   (one row per update)

The updates' diagnostics are kept because a reading of a long run asks why its curve bends (a policy whose
entropy collapses makes each update's KL large), and the events that held them go with their machine.

``export`` (``python -m node_rl.compare.record RUN_OR_GRID...``) adds a chunk with what the
events hold after the last chunk, up to the run's last checkpoint, and never rewrites one.
``episode_series`` reads the chunks, then the events after them: a new machine with the chunks and a
checkpoint (and no events of earlier sessions) draws the same curves. ``run_series`` reads several tags
the same way, each kind's chunks once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..ppo.run_files import TEXT_LIMIT, opened, read_json_object, real_folder, regular_file_at, write_text
from ..ppo.outcomes import BadRequest

RECORD = "record"
# tag -> (chunk kind, column); the kinds' columns after "step"
TAGS = {"charts/episodic_return": ("episodes", "return"), "charts/episodic_length": ("episodes", "length"),
        "ode/nfe": ("nfe", "nfe"), "losses/approx_kl": ("updates", "approx_kl"),
        "losses/clipfrac": ("updates", "clipfrac"), "losses/entropy": ("updates", "entropy")}
COLUMNS = {"episodes": ("return", "length"), "nfe": ("nfe",), "updates": ("approx_kl", "clipfrac", "entropy")}


def _chunks(folder: Path, kind: str) -> list[tuple[int, int, Path]]:
    """The kind's chunks, ``(first step, last step, path)``, in step order."""
    found = []
    for path in (Path(folder) / RECORD).glob(f"{kind}-*-*.csv"):
        try:
            first, last = (int(part) for part in path.stem.split("-")[1:3])
        except ValueError:
            raise BadRequest(f"{path} is not a chunk of the episode record (named {kind}-FIRST-LAST.csv)") from None
        found.append((first, last, path))
    return sorted(found)


def recorded_until(folder: Path, kind: str = "episodes") -> int:
    """The last step the kind's chunks cover (-1 with none)."""
    chunks = _chunks(folder, kind)
    return chunks[-1][1] if chunks else -1


def _read_chunk(path: Path, columns: tuple) -> np.ndarray:
    try:
        with opened(path, TEXT_LIMIT) as stream:
            table = np.loadtxt(stream, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as error:
        raise BadRequest(f"{path} is not a chunk of the episode record: {error}") from None
    if table.size and table.shape[1] != 1 + len(columns):
        raise BadRequest(f"{path} has {table.shape[1]} columns; an episode record chunk has step,{','.join(columns)}")
    return table.reshape(-1, 1 + len(columns))


def episode_series(folder: Path, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of one tag: the record's chunks, then the events logged after them."""
    return run_series(folder, (tag,))[tag]


def run_series(folder: Path, tags) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{tag: (steps, values)}`` of several tags, as ``episode_series`` reads each, with each kind's chunks
    read once for all its tags (a paper-budget run's chunks are megabytes)."""
    logged = events_of(folder, tags)  # one pass over the event files for every tag: they are tens of megabytes
    series = {tag: logged[tag] for tag in tags if tag not in TAGS}
    for kind, columns in COLUMNS.items():
        wanted = [tag for tag in tags if TAGS.get(tag, (None,))[0] == kind]
        if not wanted:
            continue
        table, until = _recorded(folder, kind)
        for tag in wanted:
            steps, values = logged[tag]
            later = steps > until
            index = 1 + columns.index(TAGS[tag][1])
            series[tag] = (np.concatenate([table[:, 0], steps[later]]),
                           np.concatenate([table[:, index], values[later]]))
    return series


def recorded(folder: Path, kind: str = "episodes") -> np.ndarray:
    """The kind's chunks alone, as one table in step order (``step`` then ``COLUMNS[kind]``): what a commit
    holds of the run, without the events a training run may be writing."""
    return _recorded(folder, kind)[0]


def _recorded(folder: Path, kind: str) -> tuple[np.ndarray, int]:
    """``(the kind's chunks as one table, the last step they cover or -1)``."""
    chunks = _chunks(folder, kind)
    rows = [_read_chunk(path, COLUMNS[kind]) for _, _, path in chunks]
    table = np.concatenate(rows) if rows else np.zeros((0, 1 + len(COLUMNS[kind])))
    return table, chunks[-1][1] if chunks else -1


def _checkpointed_step(folder: Path) -> int:
    """Where the run's last checkpoint is (summary.json's steps): events after it are repeated on resuming."""
    steps = read_json_object(Path(folder) / "summary.json").get("total_timesteps")
    if not isinstance(steps, int):
        raise BadRequest(f"{folder}/summary.json has no step count (total_timesteps)")
    return steps


def export(folder: Path) -> list[Path]:
    """Writes a new chunk of each kind with the events after the last chunk, up to the last checkpoint; the
    paths written (none when there is nothing new)."""
    folder = Path(folder)
    stop = _checkpointed_step(folder)
    written = []
    by_tag = run_series(folder, tuple(TAGS))
    for kind, columns in COLUMNS.items():
        until = recorded_until(folder, kind)
        kind_tags = [tag for tag, (k, _) in TAGS.items() if k == kind]  # in the order of the kind's columns
        series = [by_tag[tag] for tag in kind_tags]
        steps = series[0][0]
        new = (steps > until) & (steps <= stop)
        if not new.any():
            continue
        table = np.column_stack([steps[new], *(values[new] for _, values in series)])
        path = folder / RECORD / f"{kind}-{int(table[0, 0])}-{int(table[-1, 0])}.csv"
        real_folder(path.parent)
        # repr-exact floats: the tables recomputed from the record equal those from the events
        lines = [",".join(("step", *columns))] + [",".join([str(int(row[0]))] + [repr(float(v)) for v in row[1:]])
                                                   for row in table]
        write_text(path, "\n".join(lines) + "\n")
        written.append(path)
    return written


# A run's scalars as its TensorBoard event files hold them: ``event_series(folder, tag)``.
#
# The files are read as TensorBoard would, with one difference: only the current run's. Each
# resumed session's file opens with a "restart from step s" marker (purge_step), which hides what
# earlier sessions logged from step s on; a file without one starts a run from scratch, so files
# older than the newest such file are left over from an earlier run in the same folder (one that
# failed before its first checkpoint) and are skipped.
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
    return events_of(folder, (tag,))[tag]


def events_of(folder: Path, tags) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{tag: (steps, values)}`` of several scalar tags, as ``event_series`` reads each, in one pass over the
    files."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    files = [(*_opening(path), path) for path in Path(folder).glob(EVENT_FILES)
             if regular_file_at(path)]  # a link or a FIFO refused: TensorBoard's reader would follow or block
    files = sorted((f for f in files if f[0] is not None), key=lambda f: (f[0], f[2].name))  # empty files: none
    events: dict[str, list] = {tag: [] for tag in tags}
    for _, resumed_from, path in files:
        accumulator = EventAccumulator(str(path), size_guidance={"scalars": 0})
        accumulator.Reload()
        held = accumulator.Tags()["scalars"]
        for tag in events:
            logged = accumulator.Scalars(tag) if tag in held else []
            # A fresh start drops everything before it; a resumed session what came after its checkpoint.
            events[tag] = logged if resumed_from is None else [e for e in events[tag] if e.step < resumed_from] + logged
    return {tag: (np.array([e.step for e in found], np.float64), np.array([e.value for e in found], np.float64))
            for tag, found in events.items()}
