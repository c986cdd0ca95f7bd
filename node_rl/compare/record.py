"""``python -m node_rl.compare.record RUN_OR_GRID...``: adds a chunk of each run's episode record
(``curve_chunks.export``) with what its events hold since the last chunk, and prints the files written."""

from __future__ import annotations

import argparse
import sys

from ..ppo.outcomes import BadRequest
from .curve_chunks import export
from .run_records import find_runs

PROG = "python -m node_rl.compare.record"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=PROG,
                                     description="Add a chunk of each run's episode record (record/*.csv) with "
                                                 "what its events hold since the last chunk.")
    parser.add_argument("folders", nargs="+", help="run folders, or folders holding them (a grid's --out)")
    args = parser.parse_args(argv)
    try:
        for run in find_runs(args.folders):
            for path in export(run):
                print(path)
    except BadRequest as error:
        sys.stderr.write(f"{parser.prog}: error: {' '.join(str(error).split())}\n")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
