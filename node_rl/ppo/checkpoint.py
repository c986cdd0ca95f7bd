"""A run's checkpoint and JSON records, in the forms node-rl writes them (the files are opened by ``run_files``).

A crash or a second Ctrl-C while writing leaves the previous checkpoint intact,
never a truncated one. Reading a file that is not what it should be is a one-line
``BadRequest`` naming the file, never a traceback, and never code run.
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .outcomes import BadRequest
from .run_files import CHECKPOINT_LIMIT, FileMissing, opened, write_atomically, write_text

# torch is imported by the functions that need it: config.py reads this module's JSON helpers, and building
# the command line (python -m node_rl.ppo --help) must not wait seconds for torch.
if TYPE_CHECKING:
    import torch

CHECKPOINT = "checkpoint.pt"
# Format 2 holds tensors and plain Python values only, so it loads with weights_only=True (format 1
# pickled NumPy arrays, which only an unrestricted, code-running unpickler can read).
FORMAT = 2
# What every checkpoint holds; a file without these keys is not one of ours.
REQUIRED_KEYS = ("format", "config", "iteration", "global_step", "elapsed_s", "model", "optimizer", "obs_normalizer",
                 "reward_scaler", "episodes", "rng", "env_replay", "raw_obs", "obs")


def tensors_not_arrays(value):
    """``value`` with every NumPy array made a tensor and every NumPy scalar a Python number, so that the
    checkpoint unpickles under ``weights_only=True``. Readers turn tensors back with ``np.asarray``."""
    import torch
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.array(value, copy=True))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {key: tensors_not_arrays(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(tensors_not_arrays(item) for item in value)
    return value


def array_of(value) -> np.ndarray:
    """A saved array back as a NumPy copy: from the tensor that ``tensors_not_arrays`` made (through
    ``.numpy()``: ``np.array(tensor)`` warns on NumPy 2), or from a plain list or array."""
    import torch
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy().copy()
    return np.array(value)


def save_checkpoint(path: Path, state: dict) -> None:
    import torch
    state = tensors_not_arrays({"format": FORMAT, **state})
    write_atomically(Path(path), lambda stream: torch.save(state, stream), "wb")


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
    write_text(path, json.dumps(_strict(data), indent=2, sort_keys=True, allow_nan=False) + "\n")


def is_json_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)  # JSON true/false are not counts


def is_json_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def load_checkpoint(path: Path) -> dict:
    """The checkpoint's state; BadRequest for a missing file, one that is not a node-rl checkpoint, or a field
    of the wrong type or range (``checkpoint_fields.check_fields``, naming the field).

    ``weights_only=True``: the unpickler builds tensors and plain containers only, so a crafted file
    cannot run code (it fails to load instead)."""
    path = Path(path)
    import torch
    try:
        with opened(path, CHECKPOINT_LIMIT) as stream:
            state = torch.load(stream, map_location="cpu", weights_only=True)
    except FileMissing:
        raise BadRequest(f"no checkpoint at {path}") from None
    except BadRequest:  # a link, a FIFO, an oversized file: refused in its own words
        raise
    except Exception as error:  # truncated, foreign, damaged or crafted: unpickling fails in many ways
        if isinstance(error, pickle.UnpicklingError) and "not an allowed global" in str(error):
            # an object the file would build by calling code; torch's own text goes on to advise loading
            # unsafely, which is not ours to repeat
            raise BadRequest(f"cannot read the checkpoint {path}: it holds objects other than tensors and plain "
                             "values, which are refused because loading them could run code") from None
        cause = " ".join(str(error).split())
        if "WeightsUnpickler error: " in cause:  # torch's advice before it is of no use here
            cause = cause.split("WeightsUnpickler error: ")[1].split(" Check the documentation")[0]
        cause = cause if len(cause) <= 80 else cause[:77] + "..."
        raise BadRequest(f"cannot read the checkpoint {path}: it is not a node-rl checkpoint, or it is truncated "
                         f"or damaged ({type(error).__name__}: {cause})") from None
    if not isinstance(state, dict):
        raise BadRequest(f"{path} is not a node-rl checkpoint (it holds a {type(state).__name__}, not a dict)")
    if state.get("format") != FORMAT:
        raise BadRequest(f"{path} is checkpoint format {state.get('format')!r}; this node-rl reads format {FORMAT}"
                         " (format 1 was written by node-rl before 0.2 and cannot be read safely)")
    missing = [key for key in REQUIRED_KEYS if key not in state]
    if missing:
        raise BadRequest(f"{path} is not a complete node-rl checkpoint: it lacks {', '.join(missing)}")
    from .checkpoint_fields import check_fields  # torch and gymnasium: not for the JSON helpers --help reads
    check_fields(state, path)  # every field of the right type and range: a crafted one is refused here
    return state


def rng_state(device: torch.device) -> dict:
    import torch
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict, device: torch.device) -> None:
    import torch
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])
