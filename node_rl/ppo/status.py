"""What a run's ``summary.json`` says of it (``"status"``), named.

A ``str`` enum, so that the JSON holds the plain word, a summary read back from disk compares equal to
the member, and a message prints the word."""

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
