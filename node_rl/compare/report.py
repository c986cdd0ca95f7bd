"""A comparison's report from its run folders: the records read, then the table, the aggregates and the figures.

``python -m node_rl.compare`` calls it after training (or with ``--runs``); a script can call it on any
run folders. Each folder that cannot be read is skipped with its reason (a one-line warning), never
with a traceback, and a folder tabulated twice (a copy of a run) is counted once.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..ppo import provenance
from ..ppo.outcomes import BadRequest
from . import aggregates, curves, machines, reliable, table
from .run_records import RunRecord, read_run, without_duplicates
from .stats import RESAMPLES, using_resamples


def _stderr(line: str) -> None:
    sys.stderr.write(f"warning: {line}\n")


def read_runs(folders, evaluate: bool, warn=_stderr) -> tuple[list[RunRecord], list[tuple[Path, str]]]:
    """``(records, skipped)``: the records of the folders that can be read (their curves with them), and the
    ``(folder, reason)`` of the others, each with a one-line ``warn``."""
    records, skipped = [], []
    for folder in folders:
        try:
            records.append(read_run(folder, evaluate=evaluate))
        except BadRequest as error:
            reason = " ".join(str(error).split())
            warn(f"skipped {folder}: {reason}")
            skipped.append((folder, reason))
    return records, skipped


def readable_runs(folders, roots, evaluate: bool, warn=_stderr) -> list[RunRecord]:
    """The records of the folders that can be read, each run once; BadRequest when none can."""
    records, _ = read_runs(folders, evaluate, warn)
    if not records:
        raise BadRequest(f"none of the {len(folders)} run folders under {', '.join(map(str, roots))} could be "
                         "tabulated (see the warnings above)")
    records = without_duplicates(records, warn)
    elsewhere = machines.elsewhere_line(records, provenance.this_machine())
    if elsewhere is not None:
        warn(elsewhere)
    return records


def write_report(records: list[RunRecord], out: Path, failures=(), resamples: int = RESAMPLES, warn=_stderr):
    """``(table.md, table.csv, figures)`` written into ``out``: the table (with the failed runs listed), and
    for any records the learning curves, the NFE curves and the aggregates across environments."""
    groups = table.group(records)
    records = [record for runs in groups.values() for record in runs]  # ppo first, by seed
    for line in table.split_budgets(groups):
        warn(line)
    try:
        with using_resamples(resamples), reliable.kept_in(out):
            md_path, csv_path = table.write(table.rows(records), out, failures, machines.markdown(records))
            if not records:
                return md_path, csv_path, ()
            figures = (*curves.write(records, out), *curves.write_nfe(records, out))
            return md_path, csv_path, (*figures, *aggregates.write(records, out))
    except OSError as error:
        raise BadRequest(f"cannot write the table and curves into {out}: {error.strerror or error}") from None
