"""``python -m node_rl.compare``: train (or read) a grid of runs and write the table and the curves.

    python -m node_rl.compare --env-id Acrobot-v1 --models ppo node-euler node-rk4 --seeds 1 2 3 --out runs/acrobot
    python -m node_rl.compare --runs runs/acrobot runs/lunar --out results

Writes ``table.md``, ``table.csv``, ``curves.png`` and ``ep_len.png`` into ``--out``.
With ``--runs``, a folder that cannot be tabulated (unreadable summary.json or config.json,
an unfinished run, a policy that cannot be evaluated) is skipped with a one-line warning;
when none is left, the command fails (status 2).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from ..dataclass_cli import OneLineErrorParser, write_error
from ..ppo.errors import BadRequest, TrainingStopped
from . import curves, table
from .grid import run_grid
from .records import RunRecord, find_runs, read_run

PROG = "python -m node_rl.compare"


def parser() -> OneLineErrorParser:
    p = OneLineErrorParser(prog=PROG, description="Compare PPO and NODE-PPO models over seeds (the paper's Table 1).",
                           allow_abbrev=False)
    # The grid's flags default to None here, so that --runs can tell they were given (see GRID_DEFAULTS).
    p.add_argument("--env-id", nargs="+", default=None, help="environments [default: Acrobot-v1]")
    p.add_argument("--models", nargs="+", default=None,
                   help="'ppo' and any 'node-<solver>' (node-euler, node-rk4, node-dopri5...) [default: ppo node-rk4]")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="seeds [default: 1 2 3]")
    p.add_argument("--total-timesteps", type=int, default=None,
                   help="steps per run [default: the paper's budget for each environment]")
    p.add_argument("--out", default="runs/compare", help="folder of the runs and the outputs [default: runs/compare]")
    p.add_argument("--runs", nargs="+", default=None,
                   help="tabulate the finished runs under these folders instead of training a grid")
    p.add_argument("--no-eval", action="store_true", help="skip the 10-episode deterministic evaluation of each run")
    p.add_argument("--no-progress", action="store_true", help="no progress line while training")
    return p


GRID_DEFAULTS = {"env_id": ["Acrobot-v1"], "models": ["ppo", "node-rk4"], "seeds": [1, 2, 3],
                 "total_timesteps": None, "no_progress": False}


def grid_settings(args) -> None:
    """Fills in the grid's defaults; with --runs, which trains nothing, a grid flag given is refused."""
    given = [name for name in GRID_DEFAULTS if getattr(args, name) not in (None, False)]
    if args.runs and given:
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise BadRequest(f"{flags} set up a grid to train, but --runs only tabulates finished runs: drop "
                         f"{'them' if len(given) > 1 else 'it'}, or drop --runs")
    for name, default in GRID_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)


def check_out_folder(out: Path) -> None:
    """Before anything is read or trained: ``--out`` must be a folder that can be made and written."""
    existing = out.resolve()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise BadRequest(f"--out {out}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise BadRequest(f"--out {out}: {existing} is not writable")


def _write_outputs(records: list[RunRecord], out: Path):
    try:
        md_path, csv_path = table.write(table.rows(records), out)
        return md_path, csv_path, curves.write(records, out)
    except OSError as error:
        raise BadRequest(f"cannot write the table and curves into {out}: {error.strerror or error}") from None


def readable_runs(folders, roots, evaluate: bool) -> list[RunRecord]:
    """The records of the folders that can be read; a one-line warning on stderr for each of the others."""
    records = []
    for folder in folders:
        try:
            records.append(read_run(folder, evaluate=evaluate))
        except BadRequest as error:
            sys.stderr.write(f"{PROG}: warning: skipped {folder}: {' '.join(str(error).split())}\n")
    if not records:
        raise BadRequest(f"none of the {len(folders)} run folders under {', '.join(map(str, roots))} could be "
                         "tabulated (see the warnings above)")
    return records


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    out = Path(args.out)
    try:
        grid_settings(args)
        check_out_folder(out)
        if args.runs:
            records = readable_runs(find_runs(args.runs), args.runs, evaluate=not args.no_eval)
        else:
            folders = run_grid(args.env_id, args.models, args.seeds, out, args.total_timesteps,
                               progress=not args.no_progress, log=lambda line: print(line, file=sys.stderr))
            records = [read_run(folder, evaluate=not args.no_eval) for folder in folders]
        records = [record for runs in table.group(records).values() for record in runs]  # ppo first, by seed
        md_path, csv_path, curve_paths = _write_outputs(records, out)
    except BadRequest as error:
        write_error(PROG, error)
        return 2
    except TrainingStopped as error:
        write_error(PROG, error)
        return 1
    print(md_path.read_text())
    print(f"wrote {md_path}, {csv_path}, {', '.join(map(str, curve_paths))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
