"""Stopping a run cleanly: the first Ctrl-C (or a SIGTERM from a scheduler, ``timeout`` or ``docker stop``)
asks the loop to save and stop after the current update; a second Ctrl-C stops at once, unless a run file
is being written: then it stops as soon as the write is done (milliseconds).

A KeyboardInterrupt raised inside ``torch.save`` leaves torch's zip writer half way, and its cleanup fails
with a ``RuntimeError`` (``unexpected pos``) that would end the run as failed, with a traceback. So the
second Ctrl-C's handler does not raise inside ``writing()``: it notes the stop, and the block's end raises
it, as if the Ctrl-C had come a moment later.

A SIGTERM never stops at once, however many arrive: a grid's driver sends one to each worker that the
terminal's Ctrl-C has already reached, and a worker whose driver died sends itself one a second
(``compare/pools.py``); each only repeats the request to save after the update."""

from __future__ import annotations

import contextlib
import signal
import sys


class StopRequests:
    def __init__(self):
        self.requested = False
        self._writing = False  # inside writing(): a run file is being written
        self._stop_held = False  # a second Ctrl-C came during a write: the write's end stops the run
        self._previous: dict = {}

    def __enter__(self):
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[signum] = signal.signal(signum, self._handle)
            except ValueError:  # not the main thread: leave the signals alone
                pass
        return self

    def _handle(self, signum, frame):
        """The first request, and every SIGTERM: save and stop after this update."""
        self.requested = True
        if signum == signal.SIGINT:
            signal.signal(signal.SIGINT, self._stop_now)
        sys.stderr.write(f"\ninterrupted ({signal.Signals(signum).name}): saving a checkpoint after this update"
                         f"{' (Ctrl-C again to stop now)' if signum == signal.SIGINT else ''}\n")

    def _stop_now(self, signum, frame):
        """A second Ctrl-C: stop here, as Python's own handler would, unless a write would be cut short."""
        if not self._writing:
            raise KeyboardInterrupt
        if not self._stop_held:
            sys.stderr.write("\nstopping once the file being written is complete\n")
        self._stop_held = True

    @contextlib.contextmanager
    def writing(self):
        """A block that writes a run file (not nested): a second Ctrl-C inside it stops the run when the block
        ends. When the block raises, its own error ends the run, and the held stop goes with it."""
        # Clears a held stop that a Ctrl-C just after an earlier block's end superseded (raised at once).
        self._writing, self._stop_held = True, False
        try:
            yield
        finally:
            # In this order: a Ctrl-C between the two lines is no longer held but raised, here, after the write.
            self._writing = False
            held, self._stop_held = self._stop_held, False
        if held:
            raise KeyboardInterrupt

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
