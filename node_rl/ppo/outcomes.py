"""How a run ends: the word its ``summary.json`` says (``RunStatus``), and the two exceptions that end it early,
a request that cannot be trained (``BadRequest``) or training that cannot go on (``TrainingStopped``).

``RunStatus`` is a ``str`` enum, so that the JSON holds the plain word, a summary read back from disk compares
equal to the member, and a message prints the word."""

from __future__ import annotations

from enum import Enum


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
