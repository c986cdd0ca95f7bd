"""What produced a run: the versions, the code, the CPU and the device of each trained segment.

PyTorch promises bit-identical results only for one build on one kind of CPU, and physics
engines change their numbers between releases (docs/results.md, "Same seed, other bits",
measures both). So a run folder keeps ``provenance.json``: one segment for the session
that started the run and one more for each resume, each with this machine's record
(``this_machine``). Resuming, evaluating, ``load_policy`` and ``compare --runs`` compare the
record with the machine they run on and say in one line what differs (``warn_if_elsewhere``);
``compare`` states the machines of its table's runs.

Versions are read from the installed packages' metadata, never by importing them, and the
commit from git: reading a record runs nothing (the record is plain JSON).
"""

from __future__ import annotations

import datetime
import importlib.metadata
import functools
import platform
import socket
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from .checkpoint import write_json
from .run_files import FileMissing, read_json_object
from .outcomes import BadRequest

if TYPE_CHECKING:
    import torch

PROVENANCE_FILE = "provenance.json"
FORMAT = 1

# The packages whose version can change a run's numbers: record key -> distribution name.
PACKAGES = {"numpy": "numpy", "gymnasium": "gymnasium", "mujoco": "mujoco", "box2d": "box2d", "scipy": "scipy",
            "torchdiffeq": "torchdiffeq", "torchode": "torchode", "node_rl": "node-rl"}
# What changes bits: a warning names these when they differ. The commit, the OS, the host and the thread
# count are recorded but not warned about: a commit may change nothing numerical (the results pages say
# which commit trained them), and the thread count is the run's own setting (config.json).
BIT_KEYS = ("python", "torch", "torch_build", "cpu_capability", *PACKAGES, "cpu", "device")
# How a key reads in a warning or a table header.
LABELS = {"python": "Python", "torch": "torch", "torch_build": "torch build", "cpu_capability": "CPU capability",
          "node_rl": "node-rl", "cpu": "CPU", "device": "device", "commit": "node-rl commit"}


def label(key: str) -> str:
    return LABELS.get(key, key)


def _version(distribution: str) -> Optional[str]:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    """The CPU's marketing name (``/proc/cpuinfo`` on Linux; what ``platform`` knows elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _torch():
    """torch, imported when this machine is asked about: reading and comparing records needs none of it, and
    ``compare``'s modules import this one, so its ``--help`` would wait seconds for torch."""
    import torch
    return torch


def _device_name(device: torch.device) -> str:
    torch = _torch()
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda {torch.cuda.get_device_name(index)}"
    return device.type


def _git(*args: str) -> Optional[str]:
    checkout = Path(__file__).resolve().parents[2]  # node_rl/ppo/provenance.py -> the repository root
    if not (checkout / ".git").exists():  # an installed wheel, not a checkout
        return None
    try:
        done = subprocess.run(["git", "-C", str(checkout), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):  # no git here
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def code_commit() -> Optional[str]:
    """node-rl's git commit where it runs from a checkout, with ``+dirty`` when a tracked file differs from it
    (untracked files are not code that ran); None for an installed package."""
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return None
    changed = _git("status", "--porcelain", "--untracked-files=no")
    return commit + ("+dirty" if changed else "")


def this_machine(device: Optional[torch.device] = None) -> dict:
    """This process's record: versions, build, CPU, threads, OS and ``device`` (default: the CPU)."""
    torch = _torch()
    return {**_installed(), "torch_threads": torch.get_num_threads(),
            "device": _device_name(device if device is not None else torch.device("cpu"))}


@functools.lru_cache(maxsize=1)
def _installed() -> dict:
    """What cannot change while the process runs (read once: git and the metadata take milliseconds, and
    ``compare --runs`` asks for every run)."""
    torch = _torch()
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_build": f"cuda {torch.version.cuda}" if torch.version.cuda else "cpu",
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        **{key: _version(distribution) for key, distribution in PACKAGES.items()},
        "commit": code_commit(),
        "cpu": _cpu_model(),
        "os": platform.platform(),
    }


def differences(recorded: dict, here: dict, change: str = "{old} (here {new})") -> list[str]:
    """What differs in the keys that change bits, as ``"mujoco 4.0.1 (here 4.1.0)"`` (``change`` says how)."""
    return [f"{label(key)} " + change.format(old=recorded.get(key), new=here.get(key)) for key in BIT_KEYS
            if recorded.get(key) != here.get(key)]


def machine_key(record: dict) -> tuple:
    """The values that change bits: two records with equal keys are the same machine for a run's numbers."""
    return tuple(record.get(key) for key in BIT_KEYS)


def read(folder: Path) -> Optional[list[dict]]:
    """The run's segments, oldest first; None for a run that records none (trained before node-rl recorded
    provenance). A file that is there but not a record is a BadRequest naming it."""
    path = Path(folder) / PROVENANCE_FILE
    try:
        segments = read_json_object(path).get("segments")
    except FileMissing:
        return None
    if not (isinstance(segments, list) and segments and all(_is_segment(s) for s in segments)):
        raise BadRequest(f"{path} is not a provenance record (a non-empty list 'segments' of objects, each with "
                         "'from_step' and 'machine')")
    return segments


def _is_segment(segment) -> bool:
    return (isinstance(segment, dict) and isinstance(segment.get("machine"), dict)
            and isinstance(segment.get("from_step"), int))


def record_segment(folder: Path, from_step: int, device: torch.device) -> list[dict]:
    """Adds this session to the run's record; returns the record's segments, the new one last. A segment that
    trained nothing (the last one began at this same step: its session stopped before a checkpoint) is replaced,
    not kept."""
    try:
        segments = read(folder) or []
    except BadRequest:  # a damaged record is rewritten rather than stopping training; the warning said so
        segments = []
    while segments and segments[-1]["from_step"] >= from_step:
        segments.pop()
    here = this_machine(device)
    previous = segments[-1]["machine"] if segments else None
    segment = {"from_step": from_step,
               "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "host": socket.gethostname(), "machine": here,
               # a resume across a difference says so here: what changed since the segment it continues
               "differs": [] if previous is None else differences(previous, here, "{old} -> {new}")}
    if from_step > 0 and previous is None:
        segment["differs"] = None  # earlier segments recorded nothing to compare with
    segments = [*segments, segment]
    write_json(Path(folder) / PROVENANCE_FILE, {"format": FORMAT, "segments": segments})
    return segments


def ran_elsewhere(segments: Optional[list[dict]]) -> list[int]:
    """The steps from which a later segment ran on a machine that differs from its previous one."""
    return [s["from_step"] for s in (segments or [])[1:] if s.get("differs") or s.get("differs") is None]


def elsewhere_warning(folder: Path, device: torch.device, doing: str) -> Optional[str]:
    """One line saying how this machine differs from the one that trained the run's last segment, or None
    when nothing that changes bits differs (or the run records nothing: an older run)."""
    try:
        segments = read(folder)
    except BadRequest as error:
        return f"{doing} {folder}: {error}; what trained it is unknown"
    if segments is None:
        return None
    found = differences(segments[-1]["machine"], this_machine(device))
    if not found:
        return None
    mixed = " (the run itself was trained on more than one)" if ran_elsewhere(segments) else ""
    return (f"{doing} {folder}, trained on another machine or versions{mixed}: {'; '.join(found)}; "
            "its numbers will not match bit for bit here")


def warn_if_elsewhere(folder: Path, device: torch.device, doing: str) -> None:
    """Writes ``elsewhere_warning``'s line to stderr, if there is one."""
    line = elsewhere_warning(folder, device, doing)
    if line is not None:
        sys.stderr.write(f"warning: {line}\n")
