"""Checkpoints written atomically: a temporary file in the same folder, then a rename.

A crash or a second Ctrl-C while writing leaves the previous checkpoint intact,
never a truncated one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import torch

from .errors import BadRequest

CHECKPOINT = "checkpoint.pt"
FORMAT = 1


def _write_atomically(path: Path, write: Callable[[Any], None], mode: str) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, mode) as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~_umask())  # mkstemp makes files private; keep the usual permissions
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


def save_checkpoint(path: Path, state: dict) -> None:
    _write_atomically(Path(path), lambda stream: torch.save({"format": FORMAT, **state}, stream), "wb")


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
    path = Path(path)
    if not path.is_file():
        raise BadRequest(f"no checkpoint at {path}")
    # Our own file: it holds NumPy arrays and RNG states besides tensors, so weights_only cannot load it.
    # Like any pickle, a checkpoint from an untrusted source can run code when loaded.
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("format") != FORMAT:
        raise BadRequest(f"{path} is checkpoint format {state.get('format')!r}; this node-rl reads format {FORMAT}")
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
