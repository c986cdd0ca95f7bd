"""How a run ends: the word its ``summary.json`` says (``RunStatus``), and the two exceptions that end it early,
a request that cannot be trained (``BadRequest``) or training that cannot go on (``TrainingStopped``), and the
summary it leaves (``TrainingSummary``).

``RunStatus`` is a ``str`` enum, so that the JSON holds the plain word, a summary read back from disk compares
equal to the member, and a message prints the word."""

from __future__ import annotations

from enum import Enum
from typing import Optional, TypedDict

from typing_extensions import NotRequired  # typing's from Python 3.11; requires-python is 3.10


class RunStatus(str, Enum):
    RUNNING = "running"  # a session is training it now (or was killed without a word)
    FINISHED = "finished"  # it reached its budget
    INTERRUPTED = "interrupted"  # a stop request: it checkpointed after its update, and --resume continues it
    DIVERGED = "diverged"  # a non-finite loss, observation or solve: the last good checkpoint stays
    FAILED = "failed"  # anything else that raised: the last checkpoint stays

    def __str__(self) -> str:
        return self.value


class BadRequest(ValueError):
    """The request cannot be trained (unknown env, bad sizes, unusable folder...); nothing was started.
    The command line prints it as one line and exits with status 2."""


class TrainingStopped(RuntimeError):
    """Training could not go on (a non-finite loss, gradient or ODE state); the last good checkpoint is kept.
    The command line exits with status 1."""


class TrainingSummary(TypedDict):
    """What ``train`` returns and ``summary.json`` holds: the run's outcome in the words of its summary.

    ``final_return`` and ``final_ep_len`` average the last 100 training episodes (nan before the first ends);
    ``status`` is a ``RunStatus`` word and ``reason`` why it stopped early; ``resumes`` and ``ran_elsewhere_from``
    are the steps at which a session resumed, and at which one ran on another machine or versions
    (``provenance`` names the file that says which). Those two are missing from the summary of a run trained
    before runs recorded their provenance, which ``train`` returns as it is when such a run has nothing left to
    train (results/table1's runs are such)."""

    env_id: str
    policy: str
    solver: Optional[str]
    seed: int
    total_timesteps: int
    planned_timesteps: int
    final_return: float
    final_ep_len: float
    episodes: int
    elapsed_s: float
    sps: float
    iterations: int
    status: str
    reason: Optional[str]
    resumes: list[int]
    ran_elsewhere_from: NotRequired[list[int]]
    provenance: NotRequired[str]
    preset: Optional[str]
    device: str
    ode_nfe: float
    run_dir: str
