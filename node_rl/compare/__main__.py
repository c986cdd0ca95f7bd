"""``python -m node_rl.compare``: train (or read) a grid of runs and write the table and the curves.

    python -m node_rl.compare --env-id Acrobot-v1 --models ppo node-euler node-rk4 --seeds 1 2 3 --out runs/acrobot
    python -m node_rl.compare ... --jobs 8                       # 8 runs at once on this machine
    python -m node_rl.compare ... --ray auto --out /shared/grid  # a run per Ray task on this machine's cluster
    python -m node_rl.compare --runs runs/acrobot runs/lunar --out results

Writes into ``--out``: ``table.md`` and ``table.csv`` (the paper's columns with spread over seeds, and
rliable's IQM and probability of improvement per environment), ``curves.png`` and ``ep_len.png``
(and ``nfe.png`` when a NODE model is there), and the aggregates over environments of min-max
normalized scores (``aggregates.md``, ``aggregates.csv``, ``performance_profile.png``,
``sample_efficiency.png``; the random policy's returns are cached in ``random_policy.json``).
A run that fails for its own reason (it diverged, it cannot be trained) is listed in table.md with
its reason while the rest of the grid goes on, and the command then exits with status 1.
With ``--runs``, a folder that cannot be tabulated (unreadable summary.json or config.json, a
config.json that ``python -m node_rl.evaluate`` would refuse, an unfinished run, a chunk of its
episode record or an event file that cannot be read, a policy that cannot be evaluated) is skipped
with a one-line warning before anything is written, and the rest is tabulated, curves and
aggregates included; when none is left, the command fails (status 2). A grid's finished run that
cannot be tabulated gets the same warning, and is listed in table.md as failed (status 1).

``--env-id``, ``--models``, ``--seeds`` and ``--runs`` take all their values after one flag: a second
``--models`` is refused (status 2) rather than left to argparse, which would keep the last and drop
the first without a word (``--models ppo --models node-rk4`` would compare node-rk4 alone), and
rather than merged, which would train a grid that a command line meant to replace the first list
never asked for. ``--set`` and ``--allow-import`` may be given more than once: their values add up.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
from pathlib import Path

from ..dataclass_cli import OneLineErrorParser, flag, write_error
from ..ppo.envs import add_allow_import, allow_import
from ..ppo.outcomes import BadRequest, TrainingStopped
from ..ppo.wording import it_or_them, listed, only_apply
from . import report
from .run_records import find_runs
from .settings import parse_settings
from .stats import RESAMPLES

PROG = "python -m node_rl.compare"


class GivenOnce(argparse.Action):
    """A list flag (nargs="+") given once: a second one is refused, naming the list the user may have meant.

    The flags that use it default to None (see GRID_DEFAULTS), so a value already there was given."""

    def __init__(self, *args, items: str, **kwargs):
        super().__init__(*args, **kwargs)
        self.items = items

    def __call__(self, parser, namespace, values, option_string=None):
        before = getattr(namespace, self.dest)
        if before is not None:
            both = " ".join(shlex.quote(str(value)) for value in (*before, *values))
            parser.error(f"{option_string} was given twice; give all {self.items} after one {option_string}: "
                         f"{option_string} {both}")
        setattr(namespace, self.dest, values)


ONCE = " (once, every value after the flag)"
REPEATS = ("--env-id, --models, --seeds and --runs are given once each, every value after the flag: a second one "
           "is refused (argparse would keep the last alone). --set and --allow-import may be repeated: their values "
           "add up.")


def parser() -> OneLineErrorParser:
    p = OneLineErrorParser(prog=PROG, description="Compare PPO and NODE-PPO models over seeds (the paper's Table 1).",
                           epilog=REPEATS, allow_abbrev=False)
    # The grid's flags default to None here, so that --runs can tell they were given (see GRID_DEFAULTS).
    p.add_argument("--env-id", nargs="+", default=None, action=GivenOnce, items="environments",
                   help=f"environments{ONCE} [default: Acrobot-v1]")
    p.add_argument("--models", nargs="+", default=None, action=GivenOnce, items="models",
                   help="'ppo' and any 'node-<solver>' (node-euler, node-rk4, node-dopri5...), and variants of them "
                        "with settings of their own, NAME@KEY=VALUE[,KEY=VALUE...] (node-rk4@ode_steps=4, "
                        "node-rk4@latent_dim=32,hidden=128): a variant is a model of its own, with its own "
                        f"folders and table row{ONCE} [default: ppo node-rk4]")
    p.add_argument("--set", nargs="+", action="extend", default=None, metavar="KEY=VALUE",
                   help="training settings for every model of the grid, KEY a field of python -m node_rl.ppo's "
                        "config (learning_rate=1e-3 num_envs=4 ...); those of the neural-ODE torso (latent_dim, "
                        "ode_steps...) go to the NODE models only, and a variant's own settings win over these. "
                        "May be given more than once: the settings add up, each key once")
    p.add_argument("--seeds", nargs="+", type=int, default=None, action=GivenOnce, items="seeds",
                   help=f"seeds{ONCE} [default: 1 2 3]")
    p.add_argument("--total-timesteps", type=int, default=None,
                   help="steps per run [default: the paper's budget for each environment]")
    p.add_argument("--out", default="runs/compare", help="folder of the runs and the outputs [default: runs/compare]")
    p.add_argument("--runs", nargs="+", default=None, action=GivenOnce, items="run folders",
                   help=f"tabulate the finished runs under these folders instead of training a grid{ONCE}; a "
                        "folder that cannot be tabulated is skipped with a warning saying why")
    p.add_argument("--bootstrap-resamples", type=int, default=None, metavar="N",
                   help="resamples of every bootstrap interval of the tables and plots; more give steadier last "
                        f"digits, in more time (cached in --out) [default: {RESAMPLES:,}]")
    p.add_argument("--no-eval", action="store_true", help="skip the 10-episode deterministic evaluation of each run")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar of the run training in this process (--jobs 1); run events still print")
    add_allow_import(p)
    where = p.add_argument_group("where the runs train (see docs/scale-out.md)")
    where.add_argument("--jobs", type=int, default=None,
                       help="runs trained at once on this machine, each in a process of its own [default: 1, "
                            "one after another in this process]")
    where.add_argument("--ray", default=None, metavar="ADDRESS",
                       help="train each run as a Ray task: 'auto' (the cluster this machine is part of), HOST:PORT of "
                            "a cluster's head, or 'local' (start one here). Needs pip install 'node-rl[ray]', and an "
                            "absolute --out on a filesystem that every node sees (NFS, a cluster filesystem)")
    where.add_argument("--cpus-per-run", type=float, default=None, help="CPUs each Ray task asks for [default: 1]")
    where.add_argument("--gpus-per-run", type=float, default=None,
                       help="GPUs each Ray task asks for, fractions allowed; above 0, runs train on cuda [default: 0]")
    where.add_argument("--retries", type=int, default=None,
                       help="times a run is retried, from its last checkpoint, when its worker process dies (kill -9, "
                            "out of memory, a node lost); a run that fails for its own reason is never retried "
                            "[default: 2]")
    where.add_argument("--torch-threads", type=int, default=None, help="torch threads of each run [default: 1]")
    where.add_argument("--checkpoint-every", type=int, default=None,
                       help="updates between a run's checkpoints, the most a retry repeats [default: 10]")
    where.add_argument("--compile", action="store_true",
                       help="train each run with python -m node_rl.ppo's --compile (torch.compile of the update and "
                            "of a fixed-grid NODE torso's rollout; needs a C++ compiler on CPU) for the runs this "
                            "grid starts. A resumed run keeps the setting it started with, given or not, so that "
                            "one run's bits come from one kind of kernel")
    return p


GRID_DEFAULTS = {"env_id": ["Acrobot-v1"], "models": ["ppo", "node-rk4"], "seeds": [1, 2, 3], "set": [],
                 "total_timesteps": None, "no_progress": False, "jobs": 1, "ray": None, "cpus_per_run": None,
                 "gpus_per_run": None, "retries": 2, "torch_threads": 1, "checkpoint_every": None,
                 "compile": False}
RAY_ONLY = ("cpus_per_run", "gpus_per_run")


def grid_settings(args) -> None:
    """Fills in the grid's defaults; with --runs, which trains nothing, a grid flag given is refused."""
    given = [name for name in GRID_DEFAULTS if getattr(args, name) not in (None, False)]
    if args.runs and given:
        raise BadRequest(f"{listed(map(flag, given), 'sets up', 'set up')} a grid to train, but --runs only "
                         f"tabulates finished runs: drop {it_or_them(given)}, or drop --runs")
    for name, default in GRID_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)


def check_launch(args) -> None:
    """Where the runs train: flags that fit together, values in range; Ray installed when asked for."""
    for name, least in (("jobs", 1), ("retries", 0), ("torch_threads", 1), ("checkpoint_every", 1),
                        ("bootstrap_resamples", 1)):
        value = getattr(args, name)
        if value is not None and value < least:
            raise BadRequest(f"{flag(name)} must be at least {least}, got {value}")
    if args.ray is None:
        given = [flag(name) for name in RAY_ONLY if getattr(args, name) is not None]
        if given:
            raise BadRequest(f"{only_apply(given)} to Ray tasks: add --ray ADDRESS, or drop {it_or_them(given)}")
        return
    if args.jobs != 1:
        raise BadRequest("--jobs is for this machine; with --ray, the cluster trains as many runs at once as it "
                         "has CPUs (and GPUs) for: set --cpus-per-run instead")
    for name, ok, allowed in (("cpus_per_run", lambda v: v > 0, "above 0"),
                              ("gpus_per_run", lambda v: v >= 0, "0 or more")):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and ok(value)):
            raise BadRequest(f"{flag(name)} must be a number {allowed}, got {value}")
    from .ray_pool import check_ray_address, check_ray_installed  # imports the trainer: only for --ray
    check_ray_address(args.ray)
    check_ray_installed()
    if not Path(args.out).is_absolute():
        raise BadRequest(f"--out {args.out} is relative: with --ray every node writes its runs there, so it must be "
                         "an absolute path on a filesystem that every node sees (NFS, a cluster filesystem)")


def make_pool(args, log):
    from .pools import InlinePool, ProcessPool  # the trainer's imports: only for a grid that trains
    if args.ray is not None:
        from .ray_pool import RayPool
        return RayPool(args.ray, args.cpus_per_run or 1.0, args.gpus_per_run or 0.0, log)
    return ProcessPool(args.jobs, args.torch_threads) if args.jobs > 1 else InlinePool()


def run_overrides(args) -> dict:
    """The settings of every run that --set and the launch flags give."""
    overrides = {**parse_settings(args.set, "--set"), "torch_threads": args.torch_threads}
    if args.checkpoint_every is not None:
        overrides["checkpoint_every"] = args.checkpoint_every
    if args.gpus_per_run:
        overrides["device"] = "cuda"
    if args.compile:  # for new runs: a resume keeps the run's own (RunTask.resume_overrides)
        overrides["compile"] = True
    return overrides


def check_out_folder(out: Path) -> None:
    """Before anything is read or trained: ``--out`` must be a folder that can be made and written."""
    existing = out.resolve()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise BadRequest(f"--out {out}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise BadRequest(f"--out {out}: {existing} is not writable")


def _warn(line: str) -> None:
    sys.stderr.write(f"{PROG}: warning: {line}\n")


def train_and_read(args, out: Path, log):
    """Trains the grid's missing runs; the records of the finished ones and the (env, model, seed, reason) of
    the failed ones. None when a stop request ended the grid."""
    from .scheduler import train_grid  # plans with the trainer's checks: torch, gymnasium, the solvers
    result = train_grid(args.env_id, args.models, args.seeds, out, args.total_timesteps, not args.no_progress,
                        run_overrides(args), log, lambda: make_pool(args, log), args.retries)
    if result.interrupted:
        return None
    failures = [(run.env_id, run.model, run.seed, reason) for run, reason in result.failed.items()]
    finished = {run.folder: run for run in result.finished}
    records, skipped = report.read_runs(list(finished), evaluate=not args.no_eval, warn=_warn)
    # A cell of the grid missing from the table is listed with the failed runs, and the command exits with 1.
    failures += [(finished[folder].env_id, finished[folder].model, finished[folder].seed,
                  f"trained, but cannot be tabulated: {reason}") for folder, reason in skipped]
    return records, failures


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    out = Path(args.out)
    log = lambda line: print(line, file=sys.stderr, flush=True)
    failures = []
    allow_import(*args.allow_import)
    try:
        grid_settings(args)
        check_launch(args)
        check_out_folder(out)
        if args.runs:
            records = report.readable_runs(find_runs(args.runs), args.runs, evaluate=not args.no_eval, warn=_warn)
        else:
            trained = train_and_read(args, out, log)
            if trained is None:
                write_error(PROG, "the grid was stopped; each stopped run kept its last checkpoint, and the same "
                                  "command resumes them")
                return 130
            records, failures = trained
        md_path, csv_path, curve_paths = report.write_report(records, out, failures,
                                                             args.bootstrap_resamples or RESAMPLES, warn=_warn)
    except BadRequest as error:
        write_error(PROG, error)
        return 2
    except TrainingStopped as error:
        write_error(PROG, error)
        return 1
    except KeyboardInterrupt:
        write_error(PROG, "stopped at once (a second Ctrl-C); each run kept its last checkpoint")
        return 130
    print(md_path.read_text())
    print(f"wrote {md_path}, {csv_path}{''.join(', ' + str(path) for path in curve_paths)}")
    if failures:
        write_error(PROG, f"{len(failures)} of the grid's runs failed (listed in {md_path})")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
