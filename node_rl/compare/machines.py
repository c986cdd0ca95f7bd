"""What trained a table's runs: the machines and versions of their segments (provenance.json).

The same seed gives other numbers on another CPU or with another MuJoCo (docs/results.md,
"Same seed, other bits"), so a table says where its runs came from: ``markdown`` lists each
machine (the values that change bits, ``provenance.BIT_KEYS``) with its runs, and flags a
grid that mixes machines, code or runs resumed elsewhere; ``by_step`` says which machine
trained which steps of one run; ``elsewhere_line`` is ``compare --runs``'s one warning when
this machine is not the runs' own.

A run here is anything with a ``name`` and provenance ``segments``: a ``RunRecord``, or a
``RunMachines`` for a run that has not finished (docs/results/paper_budget.sh reads its grid
so while it trains).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from ..ppo import provenance
from .run_records import RunRecord

SHOWN_RUNS = 3  # runs named in a line before "and N more"


@dataclass(frozen=True)
class RunMachines:
    """What this module reads of a run: its name and its provenance.json's segments (None: not recorded)."""
    name: str
    segments: Optional[list]

    @classmethod
    def of(cls, folder: Path, name: str) -> "RunMachines":
        return cls(name, provenance.read(folder))


def _names(records) -> str:
    names = [record.name for record in records]
    more = f" and {len(names) - SHOWN_RUNS} more" if len(names) > SHOWN_RUNS else ""
    return ", ".join(names[:SHOWN_RUNS]) + more


def _describe(machine: dict) -> str:
    packages = ", ".join(f"{provenance.label(key)} {machine.get(key)}" for key in provenance.PACKAGES)
    return (f"CPU {machine.get('cpu')} ({machine.get('cpu_capability')}), device {machine.get('device')}; "
            f"Python {machine.get('python')}, torch {machine.get('torch')} ({machine.get('torch_build')}), {packages}")


def _short(commit: Optional[str]) -> str:
    if not commit:
        return "not a checkout"
    bare, dirty, _ = commit.partition("+")
    return bare[:7] + ("+" + _ if dirty else "")


def machines_of(records: list[RunRecord]) -> "OrderedDict[tuple, dict]":
    """Each distinct machine (by ``machine_key``) in order of appearance: its record, the runs that trained a
    segment on it, and the commits they ran."""
    found: OrderedDict = OrderedDict()
    for record in records:
        for segment in record.segments or ():
            entry = found.setdefault(provenance.machine_key(segment["machine"]),
                                     {"machine": segment["machine"], "runs": [], "commits": []})
            if record not in entry["runs"]:
                entry["runs"].append(record)
            commit = _short(segment["machine"].get("commit"))
            if commit not in entry["commits"]:
                entry["commits"].append(commit)
    return found


def letters(machines: "OrderedDict[tuple, dict]") -> dict:
    """A short name per machine of ``machines_of``, in its order: A, B, ... (M27 and on past Z)."""
    return {key: chr(ord("A") + i) if i < 26 else f"M{i + 1}" for i, key in enumerate(machines)}


def by_step(record: RunRecord, names: dict) -> str:
    """Which machine (``names``: ``letters``) trained which steps of the run, as "A from step 0, B from step
    552,960"; a resume on the same machine is no change."""
    parts, last = [], None
    for segment in record.segments or ():
        key = provenance.machine_key(segment["machine"])
        if key != last:
            parts.append(f"{names[key]} from step {segment['from_step']:,}")
            last = key
    return ", ".join(parts) if parts else "not recorded"


def _resumed_elsewhere(record: RunRecord) -> list[int]:
    return [step for step in provenance.ran_elsewhere(record.segments) if step > 0]


def markdown(records: list[RunRecord]) -> str:
    """The provenance section of table.md."""
    machines = machines_of(records)
    names = letters(machines)
    lines = ["Provenance: what trained the runs (each run's provenance.json, a segment for its start and one "
             "for each resume).", ""]
    for key, entry in machines.items():
        runs = len(entry["runs"])
        lines.append(f"- Machine {names[key]} ({runs} run{'s' if runs != 1 else ''}; node-rl commit "
                     f"{', '.join(entry['commits'])}): {_describe(entry['machine'])}.")
    unrecorded = [record for record in records if record.segments is None]
    if unrecorded:
        lines.append(f"- Not recorded: {len(unrecorded)} of {len(records)} runs ({_names(unrecorded)}) were "
                     "trained before node-rl recorded provenance; what trained them is known only from the text "
                     "that reports them.")
    if len(machines) > 1:
        lines.append(f"- **Mixed:** the runs come from {len(machines)} machines or version sets "
                     f"({', '.join(names.values())}); the same seed gives other numbers on each.")
    commits = {commit for entry in machines.values() for commit in entry["commits"]}
    if len(commits) > 1:
        lines.append(f"- **Mixed code:** the runs trained from {len(commits)} commits ({', '.join(sorted(commits))}).")
    for record in records:
        steps = _resumed_elsewhere(record)
        if steps:
            lines.append(f"- **Resumed elsewhere:** {record.name} ran on another machine or versions from step "
                         f"{', '.join(f'{step:,}' for step in steps)}.")
    return "\n".join(lines) + "\n"


def elsewhere_line(records: list[RunRecord], here: dict) -> Optional[str]:
    """One warning for the runs whose last segment differs from this machine in anything that changes bits;
    None when every recorded run matches."""
    by_difference: OrderedDict = OrderedDict()
    for record in records:
        if record.segments:
            found = provenance.differences(record.segments[-1]["machine"], here)
            if found:
                by_difference.setdefault("; ".join(found), []).append(record)
    if not by_difference:
        return None
    count = sum(len(runs) for runs in by_difference.values())
    parts = [f"{difference} [{_names(runs)}]" for difference, runs in by_difference.items()]
    return (f"{count} of {len(records)} runs were trained on another machine or versions than this one: "
            f"{' / '.join(parts)}; what is computed here from them (evaluations) will not match bit for bit")
