"""``python -m node_rl.compare`` with one bad run among good ones (issue 38, items 11-13): a run whose
episode record or event files cannot be read, or whose config.json evaluate would refuse, is skipped with
its reason before anything is written, and the rest is tabulated with curves and aggregates; a list flag
given twice is refused."""

import csv
import json
import os
import shutil
import subprocess
import sys

import pytest

from node_rl.compare.__main__ import main
from node_rl.compare.curve_chunks import export
from node_rl.evaluate import main as evaluate_main

from ppo_helpers import stderr_lines

PROG = "python -m node_rl.compare"
TINY_SET = ["--set", "num_envs=2", "num_steps=16", "num_minibatches=2", "update_epochs=1"]
GRID = ["--env-id", "CartPole-v1", "--models", "ppo", "--seeds", "1", "2", "--total-timesteps", "64", *TINY_SET,
        "--no-progress", "--no-eval", "--bootstrap-resamples", "200"]
OUTPUTS = ("table.md", "table.csv", "curves.png", "ep_len.png", "aggregates.md", "aggregates.csv")


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A tiny grid of two finished runs (ppo, seeds 1 and 2), its outputs written once."""
    out = tmp_path_factory.mktemp("bad-runs") / "grid"
    assert main([*GRID, "--out", str(out)]) == 0
    return out


def seed_folder(grid, seed: int):
    return grid / "CartPole-v1" / "ppo" / f"seed-{seed}"


@pytest.fixture
def two_runs(grid, tmp_path):
    """Copies of the grid's two runs, ``(good, bad)``: the test damages the second."""
    return tuple(shutil.copytree(seed_folder(grid, seed), tmp_path / "runs" / f"seed-{seed}").resolve()
                 for seed in (1, 2))


def tabulated_seeds(out) -> list[str]:
    with (out / "table.csv").open() as stream:
        return [row["seeds"] for row in csv.DictReader(stream)]


def two_column_chunk(run) -> str:
    """The run's episodes in a chunk of the record, then that chunk cut to step,return."""
    chunk, = (path for path in export(run) if path.name.startswith("episodes-"))
    chunk.write_text("step,return\n24,12.0\n")
    return f"{chunk} has 2 columns; an episode record chunk has step,return,length"


def fifo_events(run) -> str:
    fifo = run / "events.out.tfevents.1.fifo"
    os.mkfifo(fifo)
    return f"{fifo} is a FIFO (named pipe), not a regular file"


def linked_events(run) -> str:
    link = run / "events.out.tfevents.1.link"
    link.symlink_to(next(run.glob("events.out.tfevents.*")))
    return f"{link} is a symbolic link, not a regular file"


BAD_CURVES = {"a 2-column episodes chunk": two_column_chunk, "an event file that is a FIFO": fifo_events,
              "an event file that is a link": linked_events}


def the_skip(lines, folder, problem) -> bool:
    """Whether ``lines`` are one warning: the folder skipped, for the problem."""
    prefix = f"{PROG}: warning: skipped {folder}: "
    return len(lines) == 1 and lines[0].startswith(prefix) and problem in lines[0]


def status_of(argv) -> int:
    """``main(argv)``'s exit status, whether it returns it or argparse raises SystemExit."""
    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


def compare_runs(runs, out) -> int:
    return main(["--runs", *map(str, runs), "--out", str(out), "--no-eval", "--bootstrap-resamples", "200"])


# -- item 11: a run whose curves cannot be read is skipped, up front --------------------------------

@pytest.mark.parametrize("case", sorted(BAD_CURVES))
def test_a_run_whose_curves_cannot_be_read_is_skipped_and_the_rest_gets_table_curves_and_aggregates(
        two_runs, tmp_path, capsys, case):
    good, bad = two_runs
    problem = BAD_CURVES[case](bad)
    out = tmp_path / "out"
    assert compare_runs([good.parent], out) == 0
    err = stderr_lines(capsys.readouterr().err)
    assert the_skip(err, bad, problem), err
    assert tabulated_seeds(out) == ["1"]
    assert all((out / name).is_file() for name in OUTPUTS), sorted(path.name for path in out.iterdir())


def test_when_the_only_run_has_a_bad_chunk_nothing_is_written(two_runs, tmp_path, capsys):
    _, bad = two_runs
    problem = two_column_chunk(bad)
    out = tmp_path / "out"
    assert compare_runs([bad], out) == 2
    assert stderr_lines(capsys.readouterr().err) == [
        f"{PROG}: warning: skipped {bad}: {problem}",
        f"{PROG}: error: none of the 1 run folders under {bad} could be tabulated (see the warnings above)"]
    assert not out.exists()


def test_a_grids_finished_run_with_a_bad_chunk_is_listed_as_failed_and_the_rest_tabulated(grid, tmp_path, capsys):
    copy = shutil.copytree(grid, tmp_path / "grid")
    for name in OUTPUTS:
        (copy / name).unlink()
    problem = two_column_chunk(seed_folder(copy, 2))
    assert main([*GRID, "--out", str(copy)]) == 1  # nothing to train: both runs are read
    err = stderr_lines(capsys.readouterr().err)
    assert f"{PROG}: warning: skipped {seed_folder(copy, 2)}: {problem}" in err, err
    assert err[-1] == f"{PROG}: error: 1 of the grid's runs failed (listed in {copy / 'table.md'})", err
    assert tabulated_seeds(copy) == ["1"]
    assert f"| CartPole-v1 | ppo | 2 | trained, but cannot be tabulated: {problem} |" in (copy / "table.md").read_text()
    assert all((copy / name).is_file() for name in OUTPUTS)


# -- item 12: config.json gets evaluate's checks ----------------------------------------------------

def test_a_config_that_evaluate_refuses_is_skipped_with_evaluates_words(two_runs, tmp_path, capsys):
    good, bad = two_runs
    config = json.loads((bad / "config.json").read_text())
    (bad / "config.json").write_text(json.dumps({**config, "hidden": "sixty-four", "total_timesteps": "64"}))
    assert evaluate_main([str(bad), "--episodes", "1"]) == 2
    refusal, = stderr_lines(capsys.readouterr().err)
    said = refusal.removeprefix("python -m node_rl.evaluate: error: ")
    assert said == f'{bad}/config.json: total_timesteps must be an int or null, got "64"'
    out = tmp_path / "out"
    assert compare_runs([good, bad], out) == 0
    assert stderr_lines(capsys.readouterr().err) == [f"{PROG}: warning: skipped {bad}: {said}"]
    assert tabulated_seeds(out) == ["1"]


def test_compare_runs_still_loads_neither_the_trainer_nor_the_policy(two_runs, tmp_path):
    """The config check is PPOConfig.from_saved (node_rl/ppo/config.py), not evaluate's loading of a policy."""
    code = ("import sys; from node_rl.compare.__main__ import main; "
            f"assert main(['--runs', {str(two_runs[0])!r}, '--out', {str(tmp_path / 'out')!r}, '--no-eval', "
            "'--bootstrap-resamples', '200']) == 0; "
            "print(sorted(m for m in ('node_rl.ppo.trainer', 'node_rl.policy', 'node_rl.evaluate', 'node_rl.solvers') "
            "if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"


# -- item 13: a list flag given twice is refused ---------------------------------------------------

BASE = {"--env-id": ["CartPole-v1"], "--models": ["ppo"], "--seeds": ["1"]}
REPEATED = {  # the flag given twice, the values of each, and the words of the refusal
    "--models": (["ppo"], ["node-rk4"], "models"),
    "--env-id": (["CartPole-v1"], ["Acrobot-v1"], "environments"),
    "--seeds": (["1"], ["2", "3"], "seeds"),
}


@pytest.mark.parametrize("flag", sorted(REPEATED))
def test_a_grid_flag_given_twice_is_refused_before_anything_trains(tmp_path, capsys, flag):
    first, second, items = REPEATED[flag]
    out = tmp_path / "out"
    base = [word for name, values in BASE.items() if name != flag for word in (name, *values)]
    argv = [*base, flag, *first, flag, *second, "--total-timesteps", "64", *TINY_SET, "--no-progress", "--no-eval",
            "--out", str(out)]
    assert status_of(argv) == 2
    assert stderr_lines(capsys.readouterr().err) == [
        f"{PROG}: error: {flag} was given twice; give all {items} after one {flag}: "
        f"{flag} {' '.join(first + second)} (see --help)"]
    assert not out.exists()


def test_runs_given_twice_is_refused(two_runs, tmp_path, capsys):
    good, other = two_runs
    out = tmp_path / "out"
    assert status_of(["--runs", str(good), "--runs", str(other), "--no-eval", "--out", str(out)]) == 2
    assert stderr_lines(capsys.readouterr().err) == [
        f"{PROG}: error: --runs was given twice; give all run folders after one --runs: --runs {good} {other} "
        "(see --help)"]
    assert not out.exists()


def test_the_help_says_which_flags_are_given_once_and_which_add_up(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    shown = " ".join(capsys.readouterr().out.split())
    assert "--env-id, --models, --seeds and --runs are given once each, every value after the flag: a second one " \
           "is refused" in shown
    assert "--set and --allow-import may be repeated: their values add up" in shown
