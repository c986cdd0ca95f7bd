"""A progress line: steps, recent mean return, SPS and ETA.

On a terminal it redraws one line in place; in a log file (CI, nohup) it writes a
line at most every ``interval_s`` seconds and at the end, so logs stay readable.
"""

from __future__ import annotations

import math
import sys
import time


def clock_time(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Progress:
    def __init__(self, total_steps: int, enabled: bool = True, stream=None, interval_s: float = 10.0):
        self.total_steps, self.enabled = total_steps, enabled
        self.stream = stream or sys.stderr
        self.interactive = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval_s = interval_s
        self._last_line = -math.inf

    def line(self, steps: int, mean_return: float, sps: float) -> str:
        fraction = min(steps / self.total_steps, 1.0) if self.total_steps else 1.0
        filled = int(round(20 * fraction))
        eta = (self.total_steps - steps) / sps if sps > 0 else math.inf
        shown_return = "-" if math.isnan(mean_return) else f"{mean_return:.1f}"
        return (f"[{'#' * filled}{'.' * (20 - filled)}] {steps:,}/{self.total_steps:,} steps "
                f"| return {shown_return} | {sps:,.0f} SPS | ETA {clock_time(eta)}")

    def update(self, steps: int, mean_return: float, sps: float, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if self.interactive:
            self.stream.write("\r" + self.line(steps, mean_return, sps) + ("\n" if final else ""))
        elif final or now - self._last_line >= self.interval_s:
            self.stream.write(self.line(steps, mean_return, sps) + "\n")
            self._last_line = now
        self.stream.flush()
