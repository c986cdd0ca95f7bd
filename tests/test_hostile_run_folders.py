"""Run folders and ``--out`` folders as a hostile user would hand them over (issue 38, items 1-3, 7, 8 and 10):
links at the names the tools write, a FIFO where a file should be, JSON nested 100,000 deep, a checkpoint
that does not fit, a tracking refusal. Nothing is written through a link, no read blocks, every refusal is
one line and leaves the folder byte for byte as it was.

Every command that could hang on the code before (a FIFO) runs in a subprocess with a timeout."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from node_rl.compare.__main__ import main as compare_main
from node_rl.evaluate import main as evaluate_main
from node_rl.ppo.__main__ import main as ppo_main

from ppo_helpers import TINY, run_cli, stderr_lines, train_tiny_run

DEEP = "[" * 100_000 + "]" * 100_000
VICTIM_TEXT = "a file of the user's that no node-rl command may change\n"
TINY_SET = ["--set", "num_envs=2", "num_steps=16", "num_minibatches=2", "update_epochs=1"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("hostile") / "run", steps=64)


@pytest.fixture
def run(finished_run, tmp_path):
    copy = tmp_path / "RUN"
    shutil.copytree(finished_run, copy, symlinks=True)
    return copy


@pytest.fixture
def victim(tmp_path):
    path = tmp_path / "victim.txt"
    path.write_text(VICTIM_TEXT)
    return path


def folder_bytes(folder: Path) -> dict:
    """Every entry under ``folder`` as it is on disk, links and FIFOs included, without following any."""
    found = {}
    for path in sorted(Path(folder).rglob("*")):
        mode = os.lstat(path).st_mode
        name = str(path.relative_to(folder))
        if stat.S_ISLNK(mode):
            found[name] = ("link", os.readlink(path))
        elif stat.S_ISREG(mode):
            found[name] = ("file", path.read_bytes())
        elif not stat.S_ISDIR(mode):
            found[name] = ("special", stat.S_IFMT(mode))
    return found


def one_error_line(err: str, prog: str) -> str:
    lines = [line for line in stderr_lines(err) if "warning:" not in line]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"python -m {prog}: error: "), lines
    return lines[0]


def run_subprocess(module: str, *args, timeout: float = 240) -> subprocess.CompletedProcess:
    """``python -m module args`` in a fresh process; a hang fails the test instead of hanging it."""
    try:
        return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"python -m {module} {' '.join(map(str, args))} did not finish in {timeout:.0f} s (it blocked)")


# -- 1. the lock -------------------------------------------------------------------------------------

def _link_lock(run: Path, victim: Path) -> None:
    (run / ".lock").unlink(missing_ok=True)
    (run / ".lock").symlink_to(victim)


def test_a_lock_link_is_not_written_by_a_resume_with_nothing_to_train(run, victim, capsys):
    _link_lock(run, victim)
    before = folder_bytes(run)
    assert run_cli(["--resume", run, "--total-timesteps", "64"]) == 0
    assert "nothing to train" in capsys.readouterr().err
    assert victim.read_text() == VICTIM_TEXT
    assert folder_bytes(run) == before


def test_a_lock_link_is_not_written_by_a_refused_new_run(run, victim, capsys):
    _link_lock(run, victim)
    before = folder_bytes(run)
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", "64",
                    "--run-dir", run]) == 2
    assert "already holds a run" in one_error_line(capsys.readouterr().err, "node_rl.ppo")
    assert victim.read_text() == VICTIM_TEXT
    assert folder_bytes(run) == before


def test_a_resume_that_would_train_refuses_a_lock_link(run, victim, capsys):
    _link_lock(run, victim)
    before = folder_bytes(run)
    assert run_cli(["--resume", run, "--total-timesteps", "96"]) == 2
    error = one_error_line(capsys.readouterr().err, "node_rl.ppo")
    assert f"{run}/.lock is a symbolic link" in error
    assert victim.read_text() == VICTIM_TEXT
    assert folder_bytes(run) == before


def test_a_hard_linked_lock_is_refused(run, victim, capsys):
    (run / ".lock").unlink(missing_ok=True)
    os.link(victim, run / ".lock")
    assert run_cli(["--resume", run, "--total-timesteps", "96"]) == 2
    assert "has 2 names (hard links)" in one_error_line(capsys.readouterr().err, "node_rl.ppo")
    assert victim.read_text() == VICTIM_TEXT


# -- 10. links at the names the tools write ------------------------------------------------------------

@pytest.mark.parametrize("name", ["summary.json", "provenance.json"])
def test_a_resume_replaces_a_link_at_a_name_it_writes(run, victim, name, capsys):
    """A resume reads neither of these before it writes them; the link itself is replaced."""
    victim.write_bytes((run / name).read_bytes())
    original = victim.read_bytes()
    (run / name).unlink()
    (run / name).symlink_to(victim)
    assert run_cli(["--resume", run, "--total-timesteps", "96"]) == 0
    assert victim.read_bytes() == original
    assert stat.S_ISREG(os.lstat(run / name).st_mode)
    assert json.loads((run / "summary.json").read_text())["total_timesteps"] == 96


@pytest.mark.parametrize("name", ["config.json", "checkpoint.pt"])
def test_a_resume_refuses_a_link_at_a_name_it_reads(run, victim, name, capsys):
    victim.write_bytes((run / name).read_bytes())
    (run / name).unlink()
    (run / name).symlink_to(victim)
    before = folder_bytes(run)
    assert run_cli(["--resume", run, "--total-timesteps", "96"]) == 2
    assert f"{run}/{name} is a symbolic link, not a regular file" in one_error_line(capsys.readouterr().err,
                                                                                     "node_rl.ppo")
    assert folder_bytes(run) == before


def test_compare_writes_no_output_through_a_link(run, tmp_path, capsys):
    """Every file compare --runs writes in --out (and evaluation.json in the run), each a link to a file of the
    user's beforehand: each link is replaced by compare's file, and no target changes."""
    first = tmp_path / "first"
    assert compare_main(["--runs", str(run), "--out", str(first), "--bootstrap-resamples", "200"]) == 0
    written = sorted(p.name for p in first.iterdir() if p.is_file())
    assert {"table.md", "table.csv", "curves.png", "ep_len.png", "bootstrap_cache.json"} <= set(written)
    out = tmp_path / "out"
    out.mkdir()
    targets = {}
    for name in [*written, "../RUN/evaluation.json"]:
        target = tmp_path / f"victim-{Path(name).name}"
        target.write_text(VICTIM_TEXT)
        link = (out / name).resolve() if name.startswith("..") else out / name
        link.unlink(missing_ok=True)
        link.symlink_to(target)
        targets[link] = target
    assert compare_main(["--runs", str(run), "--out", str(out), "--bootstrap-resamples", "200"]) == 0
    for link, target in targets.items():
        assert target.read_text() == VICTIM_TEXT, f"compare wrote through {link}"
        assert stat.S_ISREG(os.lstat(link).st_mode), f"{link} is still a link"


def _plant_links(folder: Path, names, victims: Path) -> dict:
    """A link at each ``folder/name`` to a file of the user's of its own; returns {link: victim}."""
    planted = {}
    for name in names:
        victim = victims / f"victim-{name}"
        victim.write_text(VICTIM_TEXT)
        (folder / name).unlink(missing_ok=True)
        (folder / name).symlink_to(victim)
        planted[folder / name] = victim
    return planted


def _nothing_written_through(planted: dict) -> None:
    for link, victim in planted.items():
        assert victim.read_text() == VICTIM_TEXT, f"written through {link}"
        assert stat.S_ISREG(os.lstat(link).st_mode), f"{link} is still a link"


def test_a_grid_writes_nothing_through_links_at_every_name_it_writes(tmp_path, capsys):
    """A grid of both kinds of model, its run folders laid out beforehand with a link at every name a run
    writes (a run that failed before its first checkpoint leaves such a folder), then the table of the same
    runs into an --out holding a link at every name compare writes there: no link is written through."""
    victims, grid = tmp_path / "victims", tmp_path / "grid"
    victims.mkdir()
    run_names = ["config.json", "summary.json", "provenance.json", "evaluation.json", "worker.json"]
    planted = {}
    for model in ("ppo", "node-rk4"):
        folder = grid / "CartPole-v1" / model / "seed-1"
        folder.mkdir(parents=True)
        (victims / model).mkdir()
        planted.update(_plant_links(folder, run_names, victims / model))
    args = ["--env-id", "CartPole-v1", "--models", "ppo", "node-rk4", "--seeds", "1", "--total-timesteps", "64",
            *TINY_SET, "--no-progress", "--bootstrap-resamples", "200"]
    assert compare_main([*args, "--out", str(grid)]) == 0
    _nothing_written_through(planted)
    out_names = sorted(path.name for path in grid.iterdir() if path.is_file())
    assert {"table.md", "table.csv", "curves.png", "ep_len.png", "nfe.png", "aggregates.md", "aggregates.csv",
            "bootstrap_cache.json", "random_policy.json"} <= set(out_names)
    out = tmp_path / "out"
    out.mkdir()
    (victims / "out").mkdir()
    planted = _plant_links(out, out_names, victims / "out")
    assert compare_main(["--runs", str(grid), "--out", str(out), "--bootstrap-resamples", "200"]) == 0
    _nothing_written_through(planted)


def test_the_record_export_refuses_a_linked_record_folder(run, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (run / "record").symlink_to(elsewhere, target_is_directory=True)
    from node_rl.compare.record import main as record_main
    assert record_main([str(run)]) == 2
    assert f"{run}/record is a symbolic link, not a folder" in capsys.readouterr().err
    assert list(elsewhere.iterdir()) == []


# -- 2. FIFOs -----------------------------------------------------------------------------------------

def _fifo(path: Path) -> None:
    path.unlink(missing_ok=True)
    os.mkfifo(path)


@pytest.mark.parametrize("name", ["summary.json", "config.json"])
def test_compare_runs_does_not_block_on_a_fifo(run, tmp_path, name):
    _fifo(run / name)
    done = run_subprocess("node_rl.compare", "--runs", run, "--out", tmp_path / "out", "--no-eval")
    assert done.returncode == 2, done.stderr
    assert f"skipped {run}: {run}/{name} is a FIFO (named pipe), not a regular file" in done.stderr


def test_a_grid_does_not_block_on_a_fifo_summary(tmp_path):
    """The grid reads what each run folder holds before it trains; a FIFO there is a folder to train again."""
    grid = tmp_path / "grid"
    args = ["--env-id", "CartPole-v1", "--models", "ppo", "--seeds", "1", "--total-timesteps", "64", *TINY_SET,
            "--no-progress", "--no-eval", "--out", grid]
    assert run_subprocess("node_rl.compare", *args).returncode == 0
    summary = grid / "CartPole-v1" / "ppo" / "seed-1" / "summary.json"
    _fifo(summary)
    done = run_subprocess("node_rl.compare", *args)
    assert done.returncode == 0, done.stderr
    assert "summary.json is a FIFO (named pipe), not a regular file" in done.stderr + done.stdout
    assert stat.S_ISREG(os.lstat(summary).st_mode)


@pytest.mark.parametrize("name", ["config.json", "checkpoint.pt"])
def test_evaluate_and_resume_do_not_block_on_a_fifo(run, name):
    _fifo(run / name)
    for module, args in (("node_rl.evaluate", [run, "--episodes", "1"]),
                         ("node_rl.ppo", ["--resume", run, "--total-timesteps", "96"])):
        done = run_subprocess(module, *args, timeout=120)
        assert done.returncode == 2, done.stderr
        assert f"{run}/{name} is a FIFO (named pipe), not a regular file" in one_error_line(done.stderr, module)


# -- 3. JSON nested too deeply -------------------------------------------------------------------------

def _readers(run: Path, out: Path):
    """Each reader of a run folder, as ``(name, call returning (status, stderr))``."""
    def cli(main, argv):
        def call(capsys):
            try:
                status = main([str(a) for a in argv])
            except SystemExit as stop:
                status = stop.code
            return status, capsys.readouterr().err
        return call

    def load(capsys):
        from node_rl import load_policy
        try:
            load_policy(run)
        except ValueError as error:
            return 2, f"python -m load_policy: error: {error}\n"
        return 0, ""
    return {"evaluate": cli(evaluate_main, [run, "--episodes", "1"]),
            "resume": cli(ppo_main, ["--resume", run, "--total-timesteps", "96"]),
            "compare": cli(compare_main, ["--runs", run, "--out", out]),
            "load_policy": load}


NESTED_READS = {  # file -> the readers that read it
    "config.json": ("evaluate", "resume", "compare", "load_policy"),
    "summary.json": ("compare",),
}


@pytest.mark.parametrize("name,reader", [(n, r) for n, readers in NESTED_READS.items() for r in readers])
def test_deeply_nested_json_is_one_line(run, tmp_path, name, reader, capsys):
    (run / name).write_text(DEEP)
    before = folder_bytes(run)
    status, err = _readers(run, tmp_path / "out")[reader](capsys)
    assert status == 2, err
    assert f"{run}/{name} is nested too deeply to be JSON node-rl wrote" in err
    assert "Traceback" not in err and "RecursionError" not in err
    assert folder_bytes(run) == before


def test_deeply_nested_provenance_is_a_warning_and_training_goes_on(run, capsys):
    (run / "provenance.json").write_text(DEEP)
    assert run_cli(["--resume", run, "--total-timesteps", "96"]) == 0
    assert "provenance.json is nested too deeply" in capsys.readouterr().err
    assert json.loads((run / "provenance.json").read_text())["segments"]  # rewritten


@pytest.mark.parametrize("name", ["evaluation.json", "bootstrap_cache.json", "random_policy.json"])
def test_a_deeply_nested_cache_is_ignored(run, tmp_path, name, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (run if name == "evaluation.json" else out).joinpath(name).write_text(DEEP)
    assert compare_main(["--runs", str(run), "--out", str(out), "--bootstrap-resamples", "200"]) == 0
    assert "Traceback" not in capsys.readouterr().err
    assert isinstance(json.loads(((run if name == "evaluation.json" else out) / name).read_text()), dict)  # rewritten


# -- 7 and 8. a refusal changes nothing -------------------------------------------------------------------

def test_a_checkpoint_that_does_not_fit_the_networks_changes_nothing(run, capsys):
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    name = next(iter(state["model"]))
    state["model"][name] = torch.zeros(3, 3, 3)
    torch.save(state, run / "checkpoint.pt")
    before = folder_bytes(run)
    assert run_cli(["--resume", run, "--total-timesteps", "96"]) == 2
    assert "does not fit the networks config.json describes" in one_error_line(capsys.readouterr().err,
                                                                               "node_rl.ppo")
    assert folder_bytes(run) == before  # provenance, config, lock and events alike


def test_a_tracking_refusal_writes_nothing(tmp_path, monkeypatch, capsys):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb"))
    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "OUT" / "run"
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", "64", "--track",
                    "--wandb-project", "a/b", "--run-dir", run_dir]) == 2
    assert "Invalid project name 'a/b'" in one_error_line(capsys.readouterr().err, "node_rl.ppo")
    assert not (tmp_path / "OUT").exists()


def test_a_grid_refuses_a_linked_folder_under_out(tmp_path, capsys):
    """A grid makes OUT/<env>/<model>/seed-<s> and writes in it: a link at any of them would take the runs
    elsewhere, so it is refused before anything trains."""
    out, elsewhere = tmp_path / "grid", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "CartPole-v1").symlink_to(elsewhere, target_is_directory=True)
    assert compare_main(["--env-id", "CartPole-v1", "--models", "ppo", "--seeds", "1", "--total-timesteps", "64",
                         *TINY_SET, "--no-progress", "--no-eval", "--out", str(out)]) == 2
    assert f"{out}/CartPole-v1 is a symbolic link, not a folder" in one_error_line(capsys.readouterr().err,
                                                                                    "node_rl.compare")
    assert list(elsewhere.iterdir()) == []


def test_a_tracking_refusal_leaves_no_default_run_folder(tmp_path, monkeypatch, capsys):
    """Without --run-dir the run claims runs/<env>__<model>__<seed>__<time> first (so that two runs started in
    the same second never share one); a refusal after the claim takes it back."""
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb"))
    monkeypatch.chdir(tmp_path)
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", "64", "--track",
                    "--wandb-project", "a/b"]) == 2
    assert "Invalid project name 'a/b'" in one_error_line(capsys.readouterr().err, "node_rl.ppo")
    assert list((tmp_path / "runs").iterdir()) == []
