"""Stopping a run cleanly: the first Ctrl-C (or a SIGTERM from a scheduler, ``timeout`` or
``docker stop``) asks the loop to save and stop after the current update; a second Ctrl-C stops at once."""

from __future__ import annotations

import signal
import sys


class StopRequests:
    def __init__(self):
        self.requested = False
        self._previous: dict = {}

    def __enter__(self):
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[signum] = signal.signal(signum, self._handle)
            except ValueError:  # not the main thread: leave the signals alone
                pass
        return self

    def _handle(self, signum, frame):
        self.requested = True
        if signum == signal.SIGINT:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.stderr.write(f"\ninterrupted ({signal.Signals(signum).name}): saving a checkpoint after this update"
                         f"{' (Ctrl-C again to stop now)' if signum == signal.SIGINT else ''}\n")

    def __exit__(self, *exc):
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        return False


def ignore_interrupts_in_worker() -> None:
    """For environment subprocesses: a terminal's Ctrl-C, and the SIGTERM that ``timeout``, Slurm and
    Kubernetes send, reach the whole process group; a worker that dies of either takes the environments
    the main process still has to checkpoint. The main process closes the workers when it is done."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
