"""The driver's account of a grid while it trains: a line per run event (started, resumed, retried,
finished with its return, failed with its reason) and an overall line of runs done, steps and ETA.

The ETA comes from the runs' own speed: the SPS that each running run writes into its summary.json
at every checkpoint (and finished runs wrote at the end), applied to the steps that are left, with as
many runs at once as the pool trains.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Optional

from ..ppo.checkpoint import is_json_number
from ..ppo.run_files import read_json_object
from ..ppo.outcomes import BadRequest
from ..ppo.progress import clock_time
from .worker import Ended

OVERALL_EVERY_S = 60.0  # between overall lines when no event comes; events print one at once


def _summary_numbers(folder) -> tuple[int, float]:
    """(steps trained, SPS) of a run from its summary.json; (0, nan) when it has none readable yet."""
    try:
        summary = read_json_object(folder / "summary.json")
    except BadRequest:
        return 0, float("nan")
    steps, sps = summary.get("total_timesteps"), summary.get("sps")
    return (steps if is_json_number(steps) else 0), (float(sps) if is_json_number(sps) and sps > 0 else float("nan"))


class GridProgress:
    def __init__(self, runs, parallel: Optional[int], stream=None, overall_every_s: float = OVERALL_EVERY_S):
        self.runs = list(runs)
        self.parallel = parallel  # runs trained at once; None: as many as are running (a cluster)
        self.stream = stream or sys.stderr
        self.overall_every_s = overall_every_s
        self.done: set = set()
        self.failed: set = set()
        self.running: set = set()
        self.steps = {run: 0 for run in self.runs}  # steps trained, as last read
        self.sps = {run: float("nan") for run in self.runs}
        self._last_overall = time.monotonic()

    # -- events ---------------------------------------------------------------------------

    def _write(self, line: str) -> None:
        self.stream.write(line + "\n")
        self.stream.flush()

    def event(self, run, text: str) -> None:
        self._write(f"{run.cell}: {text}")

    def already_done(self, run, failed_reason: Optional[str] = None) -> None:
        self.done.add(run)
        self.steps[run], self.sps[run] = _summary_numbers(run.folder)
        if failed_reason is None:
            self.event(run, f"finished, read from {run.folder}")
        else:
            self.failed.add(run)
            self.event(run, f"failed earlier: {failed_reason}")

    def started(self, run, resumed: bool, where: str = "", from_step: Optional[int] = None) -> None:
        """``from_step``: the step a resumed run continues from, when its worker said (else summary.json's)."""
        self.running.add(run)
        self.steps[run], self.sps[run] = _summary_numbers(run.folder)
        if resumed:
            shown = f"step {self.steps[run] if from_step is None else from_step:,}"
            self.event(run, f"resumed from {shown} in {run.folder}{where}")
        else:
            self.event(run, f"started in {run.folder}{where}")

    def retried(self, run, attempt: int, retries: int, reason: str) -> None:
        self.running.discard(run)
        self.event(run, f"{reason}; retry {attempt} of {retries}, from its last checkpoint")

    def ended(self, run, outcome) -> None:
        self.running.discard(run)
        if outcome.status is Ended.FINISHED:
            self.done.add(run)
            self.steps[run], self.sps[run] = run.steps_to_train, _summary_numbers(run.folder)[1]
            shown = "-" if outcome.final_return is None else f"{outcome.final_return:.2f}"
            self.event(run, f"finished, return {shown}")
        elif outcome.status is Ended.FAILED:
            self.done.add(run)
            self.failed.add(run)
            self.event(run, f"failed: {outcome.reason}")
        else:
            self.event(run, "stopped, with its last checkpoint: the same command resumes it")
        self.overall()

    # -- the overall line -----------------------------------------------------------------

    def poll(self) -> None:
        """Reads the running runs' steps and SPS; an overall line when one is due."""
        for run in self.running:
            steps, sps = _summary_numbers(run.folder)
            self.steps[run] = max(self.steps[run], steps)
            if not math.isnan(sps):
                self.sps[run] = sps
        if time.monotonic() - self._last_overall >= self.overall_every_s:
            self.overall()

    def eta_s(self) -> float:
        left = [run for run in self.runs if run not in self.done]
        if not left:
            return 0.0
        known = [sps for run, sps in self.sps.items() if not math.isnan(sps) and run not in self.failed]
        if not known:
            return math.inf
        per_run = sum(known) / len(known)
        at_once = min(self.parallel or max(len(self.running), 1), len(left))
        steps_left = sum(max(run.steps_to_train - self.steps[run], 0) for run in left)
        return steps_left / (per_run * at_once)

    def line(self) -> str:
        total = len(self.runs)
        failed = f" ({len(self.failed)} failed)" if self.failed else ""
        waiting = total - len(self.done) - len(self.running)
        steps = sum(min(self.steps[run], run.steps_to_train) for run in self.runs)
        budget = sum(run.steps_to_train for run in self.runs)
        return (f"grid: {len(self.done)}/{total} runs done{failed}, {len(self.running)} running, {waiting} waiting "
                f"| {steps:,}/{budget:,} steps | ETA {clock_time(self.eta_s())}")

    def overall(self) -> None:
        self._last_overall = time.monotonic()
        self._write(self.line())
