"""Checkpoints written atomically: a temporary file in the same folder, then a rename.

A crash or a second Ctrl-C while writing leaves the previous checkpoint intact,
never a truncated one.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from .errors import BadRequest

CHECKPOINT = "checkpoint.pt"
# Format 2 holds tensors and plain Python values only, so it loads with weights_only=True (format 1
# pickled NumPy arrays, which only an unrestricted, code-running unpickler can read).
FORMAT = 2
# What every checkpoint holds; a file without these keys is not one of ours.
REQUIRED_KEYS = ("format", "config", "iteration", "global_step", "elapsed_s", "model", "optimizer", "obs_normalizer",
                 "reward_scaler", "episodes", "rng", "env_replay", "raw_obs", "obs")


# mkstemp makes files private (0600); run files get the usual rw-r--r--. Set on the file itself: reading
# the umask means changing it for a moment, which races other threads (TensorBoard's writer) that create files.
FILE_MODE = 0o644


def _write_atomically(path: Path, write: Callable[[Any], None], mode: str) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, mode) as stream:
            write(stream)
            stream.flush()
            os.fchmod(stream.fileno(), FILE_MODE)
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """Makes the rename itself durable: until the folder's entry is on disk, a power cut can bring back the
    old file (or none)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform whose folders cannot be opened (Windows): the rename is all there is
        return
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def tensors_not_arrays(value):
    """``value`` with every NumPy array made a tensor and every NumPy scalar a Python number, so that the
    checkpoint unpickles under ``weights_only=True``. Readers turn tensors back with ``np.asarray``."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.array(value, copy=True))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {key: tensors_not_arrays(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(tensors_not_arrays(item) for item in value)
    return value


def save_checkpoint(path: Path, state: dict) -> None:
    state = tensors_not_arrays({"format": FORMAT, **state})
    _write_atomically(Path(path), lambda stream: torch.save(state, stream), "wb")


def _strict(value):
    """nan and inf as null: strict JSON parsers (JavaScript's, jq) reject NaN."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(item) for item in value]
    return value


def write_json(path: Path, data: dict) -> None:
    text = json.dumps(_strict(data), indent=2, sort_keys=True, allow_nan=False) + "\n"
    _write_atomically(Path(path), lambda stream: stream.write(text), "w")


def load_checkpoint(path: Path) -> dict:
    """The checkpoint's state; BadRequest for a missing file or one that is not a node-rl checkpoint.

    ``weights_only=True``: the unpickler builds tensors and plain containers only, so a crafted file
    cannot run code (it fails to load instead)."""
    path = Path(path)
    if not path.is_file():
        raise BadRequest(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # torch's own text here advises loading unsafely: not ours to repeat
        raise BadRequest(f"cannot read the checkpoint {path}: it holds objects other than tensors and plain "
                         "values, which are refused because loading them could run code") from None
    except Exception as error:  # truncated, foreign or damaged: unpickling fails in many ways
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise BadRequest(f"cannot read the checkpoint {path}: {type(error).__name__}: {first_line} "
                         "(not a checkpoint of this node-rl, or damaged)") from None
    if not isinstance(state, dict):
        raise BadRequest(f"{path} is not a node-rl checkpoint (it holds a {type(state).__name__}, not a dict)")
    if state.get("format") != FORMAT:
        raise BadRequest(f"{path} is checkpoint format {state.get('format')!r}; this node-rl reads format {FORMAT}"
                         " (format 1 was written by node-rl before 0.2 and cannot be read safely)")
    missing = [key for key in REQUIRED_KEYS if key not in state]
    if missing:
        raise BadRequest(f"{path} is not a complete node-rl checkpoint: it lacks {', '.join(missing)}")
    return state


def rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])
