"""``node_rl.compare`` against stale and broken inputs: evaluations of runs extended since, corrupt
summary.json files, rows mixing budgets, event files of an earlier failed run, bad folders under
``--runs``, and a grid with a bad cell that must be refused before anything trains."""

import csv
import hashlib
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from node_rl.compare import RunRecord, read_run, rows, run_grid
from node_rl.compare.__main__ import main
from node_rl.compare.curves import episode_series
from node_rl.ppo import BadRequest, PPOConfig, resumed_config, train

from ppo_helpers import TINY_CONFIG
from tiny_envs import TEXT_OBS_ID

BATCH = TINY_CONFIG["num_envs"] * TINY_CONFIG["num_steps"]
TINY_OVERRIDES = {k: v for k, v in TINY_CONFIG.items() if k != "progress"}


def tiny_grid(out, steps, env_ids=("CartPole-v1",), models=("ppo",), seeds=(1,), log=None):
    lines = []
    folders = run_grid(list(env_ids), list(models), list(seeds), out, steps, progress=False,
                       overrides=TINY_OVERRIDES, log=lines.append if log is None else log)
    return folders, lines


GOOD_SUMMARY = {"env_id": "CartPole-v1", "policy": "mlp", "solver": None, "seed": 1, "total_timesteps": 64,
                "planned_timesteps": 64, "final_return": 20.0, "final_ep_len": 20.0, "episodes": 3, "elapsed_s": 1.5,
                "sps": 42.0, "iterations": 2, "status": "finished"}
# Every field of a run's config, as compare --runs checks it (evaluate's checks: PPOConfig.from_saved).
GOOD_CONFIG = json.loads(json.dumps(asdict(PPOConfig(env_id="CartPole-v1", policy="mlp", solver="rk4", seed=1,
                                                     total_timesteps=64))))


def fake_run(folder, summary=None, config=None, **changes):
    """A run folder of summary.json and config.json only (enough for the table with evaluation off)."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(GOOD_CONFIG) if config is None else config)
    summary = json.dumps({**GOOD_SUMMARY, **changes}) if summary is None else summary
    (folder / "summary.json").write_bytes(summary if isinstance(summary, bytes) else summary.encode())
    return folder


# Corrupt summary.json files, and the words that must name the problem.
CORRUPT_SUMMARIES = {
    "invalid JSON": (b'{"status": "finished",', "is not valid JSON (Expecting property name"),
    "a list": (b"[]", "holds a JSON array, not an object"),
    "binary bytes": (b"\x80\x04\x95\x1a\x00\x00binary", "is not JSON text (an undecodable byte at offset 0)"),
    "missing keys": (json.dumps({k: v for k, v in GOOD_SUMMARY.items() if k not in ("seed", "final_return")}),
                     "lacks 'seed', 'final_return'"),
    "wrong types": (json.dumps({**GOOD_SUMMARY, "seed": "1", "elapsed_s": True}),
                    "'seed' should be an integer, not \"1\"; 'elapsed_s' should be a number, not true"),
}


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- stale evaluations ------------------------------------------------------------------------

def test_a_run_extended_since_its_evaluation_is_evaluated_again(tmp_path):
    (folder,), _ = tiny_grid(tmp_path, BATCH)
    read_run(folder)
    cache = folder / "evaluation.json"
    evaluation = json.loads(cache.read_text())
    assert evaluation["checkpoint_sha256"] == sha256(folder / "checkpoint.pt") and evaluation["steps"] == BATCH
    # A marker planted in the cache shows when it is reused: while the checkpoint is the same, it is...
    cache.write_text(json.dumps({**evaluation, "mean_return": -12345.0}))
    assert read_run(folder).eval_return == -12345.0
    # ...but once the grid has extended the run, the table gets a new evaluation of the new policy.
    tiny_grid(tmp_path, 2 * BATCH)
    extended = read_run(folder)
    evaluation = json.loads(cache.read_text())
    assert extended.steps == 2 * BATCH and extended.eval_return != -12345.0
    assert extended.eval_return == evaluation["mean_return"]
    assert evaluation["checkpoint_sha256"] == sha256(folder / "checkpoint.pt") and evaluation["steps"] == 2 * BATCH


# -- corrupt summary.json -----------------------------------------------------------------------

@pytest.mark.parametrize("case", sorted(CORRUPT_SUMMARIES))
def test_a_corrupt_summary_is_a_one_line_error_naming_the_file(tmp_path, case):
    content, problem = CORRUPT_SUMMARIES[case]
    folder = fake_run(tmp_path / "run", summary=content)
    with pytest.raises(BadRequest) as caught:
        read_run(folder, evaluate=False)
    message = str(caught.value)
    assert message.startswith(f"{folder / 'summary.json'}") and problem in message and "\n" not in message, message


@pytest.mark.parametrize("case", ["a list", "binary bytes", "missing keys"])
def test_the_grid_resumes_a_run_whose_summary_is_corrupt(tmp_path, case):
    (folder,), _ = tiny_grid(tmp_path, BATCH)
    checkpoint = (folder / "checkpoint.pt").read_bytes()
    content, problem = CORRUPT_SUMMARIES[case]
    (folder / "summary.json").write_bytes(content if isinstance(content, bytes) else content.encode())
    _, lines = tiny_grid(tmp_path, None)  # without --total-timesteps: the run's own budget
    warning = [line for line in lines if "warning" in line]
    assert len(warning) == 1 and problem in warning[0] and str(folder / "summary.json") in warning[0], lines
    assert warning[0].endswith("resuming from its checkpoint, which rewrites it")
    summary = json.loads((folder / "summary.json").read_text())  # rewritten, with nothing trained again
    assert summary["status"] == "finished" and summary["total_timesteps"] == BATCH
    assert (folder / "checkpoint.pt").read_bytes() == checkpoint
    assert read_run(folder, evaluate=False).steps == BATCH


def test_the_grid_trains_again_a_run_with_a_corrupt_summary_and_no_checkpoint(tmp_path):
    (folder,), _ = tiny_grid(tmp_path, BATCH)
    (folder / "checkpoint.pt").unlink()
    (folder / "summary.json").write_text("[]")
    _, lines = tiny_grid(tmp_path, BATCH)
    assert any(line.endswith("it has no checkpoint, so it is trained again") for line in lines), lines
    assert read_run(folder, evaluate=False).steps == BATCH and (folder / "checkpoint.pt").is_file()


# -- rows never mix budgets ----------------------------------------------------------------------

def record(model, seed, steps, elapsed_s, final_return) -> RunRecord:
    return RunRecord(path=Path("unused"), env_id="Acrobot-v1", model=model, seed=seed, steps=steps,
                     final_return=final_return, final_ep_len=100.0, elapsed_s=elapsed_s, eval_return=float("nan"))


def test_runs_of_different_budgets_get_a_row_each_compared_with_ppo_of_their_budget():
    records = [record("node-rk4", 1, 200, 40.0, -80.0), record("ppo", 1, 100, 10.0, -200.0),
               record("ppo", 2, 100, 12.0, -100.0), record("node-rk4", 1, 100, 22.0, -120.0),
               record("ppo", 3, 200, 20.0, -90.0)]
    table_rows = rows(records)
    assert [(r["model"], r["steps"], r["seeds"]) for r in table_rows] == [
        ("ppo", [100], [1, 2]), ("node-rk4", [100], [1]), ("ppo", [200], [3]), ("node-rk4", [200], [1])]
    ppo_100, node_100, ppo_200, node_200 = table_rows
    assert ppo_100["final_return"].mean == -150.0 and ppo_200["final_return"].mean == -90.0
    assert node_100["delta_time"].mean == pytest.approx((22.0 - 11.0) / 11.0)
    assert node_100["delta_norm"].mean == pytest.approx((-120.0 + 150.0) / 150.0)
    assert node_200["delta_time"].mean == pytest.approx((40.0 - 20.0) / 20.0)
    assert node_200["delta_norm"].mean == pytest.approx((-80.0 + 90.0) / 90.0)


def test_compare_runs_writes_one_row_per_budget(tmp_path, capsys):
    for seed, steps in ((1, 64), (2, 64), (3, 128)):
        fake_run(tmp_path / "runs" / f"seed-{seed}", seed=seed, total_timesteps=steps, planned_timesteps=steps,
                 final_return=10.0 * seed)
    assert main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--no-eval"]) == 0
    with (tmp_path / "out" / "table.csv").open() as stream:
        table = [(row["model"], row["steps"], row["seeds"], float(row["final_return_mean"]))
                 for row in csv.DictReader(stream)]
    assert table == [("ppo", "64", "1 2", 15.0), ("ppo", "128", "3", 30.0)]
    assert "| CartPole-v1 | ppo | 2 | 64 |" in capsys.readouterr().out


# -- curves read the current run's events only ------------------------------------------------------

RETURNS = "charts/episodic_return"


def write_events(folder, points, purge_step=None):
    from torch.utils.tensorboard import SummaryWriter
    writer = SummaryWriter(log_dir=str(folder), purge_step=purge_step)
    for step, value in points:
        writer.add_scalar(RETURNS, value, step)
    writer.close()


def test_curves_skip_the_events_of_an_earlier_run_and_honour_resumed_sessions(tmp_path):
    write_events(tmp_path, [(5, -999.0), (15, -999.0), (35, -999.0)])  # an earlier run that failed here
    write_events(tmp_path, [(10, 1.0), (20, 2.0), (30, 3.0), (40, 4.0)])  # this run's first session
    write_events(tmp_path, [(30, 30.5), (40, 40.5), (50, 50.0)], purge_step=25)  # resumed from step 24
    steps, values = episode_series(tmp_path, RETURNS)
    assert steps.tolist() == [10, 20, 30, 40, 50] and values.tolist() == [1.0, 2.0, 30.5, 40.5, 50.0]


def test_a_run_trained_into_the_folder_of_a_failed_one_has_its_own_curve(tmp_path):
    def run(folder, seed=1, stop=None):
        return train(PPOConfig(**TINY_CONFIG, env_id="CartPole-v1", policy="mlp", seed=seed,
                               total_timesteps=4 * BATCH, run_dir=str(folder)), stop_after_iterations=stop)

    run(tmp_path / "straight")
    run(tmp_path / "reused", seed=2)  # a run whose checkpoint is gone, as if it failed before writing one
    (tmp_path / "reused" / "checkpoint.pt").unlink()
    run(tmp_path / "reused")
    run(tmp_path / "split", stop=2)  # stopped, then resumed: both sessions' episodes are the run's
    train(resumed_config(str(tmp_path / "split"), {}))
    expected = episode_series(tmp_path / "straight", RETURNS)
    assert len(expected[0]) > 0
    for folder in ("reused", "split"):
        got = episode_series(tmp_path / folder, RETURNS)
        assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1]), folder


# -- compare --runs skips bad folders -------------------------------------------------------------

BAD_FOLDERS = {  # folder: (summary.json, config.json or None for none, words of its warning)
    "list": (b"[]", json.dumps(GOOD_CONFIG), "summary.json holds a JSON array, not an object"),
    "binary": (b"\x80\x04\x95binary", json.dumps(GOOD_CONFIG), "summary.json is not JSON text"),
    "missing-key": (json.dumps({k: v for k, v in GOOD_SUMMARY.items() if k != "elapsed_s"}), json.dumps(GOOD_CONFIG),
                    "summary.json lacks 'elapsed_s'"),
    "binary-config": (json.dumps(GOOD_SUMMARY), b"\x89PNG\r\n\x1a\n\x00", "config.json is not JSON text"),
    "bad-config": (json.dumps(GOOD_SUMMARY), "[1, 2]", "config.json holds a JSON array, not an object"),
    "no-config": (json.dumps(GOOD_SUMMARY), None, "config.json is missing"),
    "unfinished": (json.dumps({**GOOD_SUMMARY, "status": "interrupted"}), json.dumps(GOOD_CONFIG),
                   "has not finished (status 'interrupted'); resume it first"),
    "no-checkpoint": (json.dumps(GOOD_SUMMARY), json.dumps(GOOD_CONFIG),
                      "checkpoint.pt is missing: the run has no policy to evaluate (--no-eval skips evaluation)"),
}


def bad_folders(root):
    for name, (summary, config, _) in BAD_FOLDERS.items():
        folder = fake_run(root / name, summary=summary, config="{}")
        config_file = folder / "config.json"
        config_file.unlink() if config is None else config_file.write_bytes(
            config if isinstance(config, bytes) else config.encode())


def test_compare_runs_skips_each_bad_folder_with_a_one_line_warning(tmp_path, capsys):
    (good,), _ = tiny_grid(tmp_path / "runs", BATCH)
    bad_folders(tmp_path / "runs" / "bad")
    problems = {name: problem for name, (_, _, problem) in BAD_FOLDERS.items()}
    # A checkpoint that does not fit its config.json (the networks' width edited since).
    mismatched = shutil.copytree(good, tmp_path / "runs" / "bad" / "mismatched")
    config = json.loads((mismatched / "config.json").read_text())
    (mismatched / "config.json").write_text(json.dumps({**config, "hidden": 32}))
    # Evaluation's own check names the mismatch; without it, load_state_dict's error is wrapped.
    problems["mismatched"] = ("was trained with hidden=64", f"cannot evaluate {mismatched.resolve()}: RuntimeError: "
                              "Error(s) in loading state_dict for ActorCritic: size mismatch")
    # Overlapping roots name the good run twice: it is read once.
    assert main(["--runs", str(tmp_path / "runs"), str(good), "--out", str(tmp_path / "out")]) == 0
    out, err = capsys.readouterr()
    warnings = [line for line in err.splitlines() if line.strip()]
    assert len(warnings) == len(problems), warnings
    for line, (name, problem) in zip(warnings, sorted(problems.items())):
        folder = (tmp_path / "runs" / "bad" / name).resolve()
        either = (problem,) if isinstance(problem, str) else problem
        assert line.startswith(f"python -m node_rl.compare: warning: skipped {folder}: "), line
        assert any(words in line for words in either), line
    with (tmp_path / "out" / "table.csv").open() as stream:
        assert [(row["model"], row["seeds"]) for row in csv.DictReader(stream)] == [("ppo", "1")]
    assert "| CartPole-v1 | ppo | 1 |" in out


def test_compare_runs_fails_when_every_folder_is_bad(tmp_path, capsys):
    bad_folders(tmp_path / "runs")
    assert main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == len(BAD_FOLDERS) + 1 and all("warning: skipped" in line for line in lines[:-1])
    assert lines[-1] == (f"python -m node_rl.compare: error: none of the {len(BAD_FOLDERS)} run folders under "
                         f"{tmp_path / 'runs'} could be tabulated (see the warnings above)")
    assert not (tmp_path / "out" / "table.md").exists()


# -- the whole grid is checked before anything trains -----------------------------------------------

BAD_GRIDS = {  # flags in place of the base grid's (each list flag is given once): what the one-line error must say
    "unknown second env": (["--env-id", "CartPole-v1", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
    "second env's batch over the budget": (["--env-id", "CartPole-v1", "HalfCheetah-v5"],
                                           "HalfCheetah-v5 ppo: --total-timesteps 1024 is less than one batch (2048"),
    "second env's spaces unsupported": (["--env-id", "CartPole-v1", TEXT_OBS_ID], f"{TEXT_OBS_ID} ppo: "),
    "seed given twice": (["--seeds", "1", "2", "1"], "--seeds gives 1 more than once"),
    "env given twice": (["--env-id", "CartPole-v1", "Acrobot-v1", "CartPole-v1"],
                        "--env-id gives CartPole-v1 more than once"),
    "negative seed": (["--seeds", "1", "-1"], "--seeds must be non-negative integers; got [1, -1]"),
}


@pytest.mark.parametrize("case", sorted(BAD_GRIDS))
def test_a_bad_cell_anywhere_in_the_grid_is_refused_before_anything_trains(tmp_path, capsys, case):
    flags, message = BAD_GRIDS[case]
    out = tmp_path / "out"
    base = {"--env-id": ["CartPole-v1"], "--models": ["ppo"], "--seeds": ["1"], "--total-timesteps": ["1024"]}
    argv = [*(word for name, values in base.items() if name not in flags for word in (name, *values)),
            "--no-progress", "--out", str(out), *flags]
    assert main(argv) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("python -m node_rl.compare: error: ") and message in lines[0], lines
    assert not out.exists()  # no run folder, no table: nothing was trained or written


def test_solver_settings_of_the_second_model_are_checked_before_the_first_trains(tmp_path):
    # Tolerances suit the adaptive dopri5; the fixed-step rk4 would ignore them, which the run's checks refuse.
    with pytest.raises(BadRequest, match="^CartPole-v1 node-rk4: --rtol"):
        run_grid(["CartPole-v1"], ["node-dopri5", "node-rk4"], [1], tmp_path, BATCH, progress=False,
                 overrides={**TINY_OVERRIDES, "rtol": 1e-4}, log=lambda line: None)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("flags, named", [
    (["--seeds", "1", "2"], "--seeds sets up"),
    (["--env-id", "CartPole-v1", "--total-timesteps", "64"], "--env-id, --total-timesteps set up"),
    (["--models", "ppo"], "--models sets up"),
    (["--no-progress"], "--no-progress sets up"),
])
def test_compare_runs_refuses_grid_flags_it_would_ignore(tmp_path, capsys, flags, named):
    """Issue 10, item 5: --runs trains nothing, so a grid flag with it would be silently ignored."""
    fake_run(tmp_path / "runs" / "a")
    assert main(["--runs", str(tmp_path / "runs"), "--no-eval", "--out", str(tmp_path / "out"), *flags]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and f"{named} a grid to train, but --runs only tabulates finished runs" in err[0], err
    assert not (tmp_path / "out").exists()


def test_an_out_folder_that_cannot_be_written_is_one_line(tmp_path, capsys):
    fake_run(tmp_path / "runs" / "a")
    blocker = tmp_path / "out"
    blocker.write_text("a file, not a folder")
    assert main(["--runs", str(tmp_path / "runs"), "--no-eval", "--out", str(blocker)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and f"--out {blocker}: {blocker} is a file, not a folder" in err[0], err


def test_the_grid_refuses_an_out_under_a_file_before_training(tmp_path, capsys):
    blocker = tmp_path / "taken"
    blocker.write_text("a file, not a folder")
    assert main(["--env-id", "CartPole-v1", "--models", "ppo", "--seeds", "1", "--total-timesteps", "64",
                 "--out", str(blocker / "grid")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and f"{blocker} is a file, not a folder" in err[0], err  # nothing started training


@pytest.mark.parametrize("flags, said", [
    (["--cpus-per-run", "2"], "--cpus-per-run only applies to Ray tasks: add --ray ADDRESS, or drop it"),
    (["--cpus-per-run", "2", "--gpus-per-run", "1"],
     "--cpus-per-run, --gpus-per-run only apply to Ray tasks: add --ray ADDRESS, or drop them"),
])
def test_compare_refuses_ray_sizes_without_ray(tmp_path, capsys, flags, said):
    """A run's Ray resources mean nothing to a grid trained on this machine: refused, in a sentence that agrees."""
    assert main(["--models", "ppo", "--seeds", "1", "--out", str(tmp_path / "out"), *flags]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and said in err[0], err
    assert not (tmp_path / "out").exists()


def test_the_grid_progress_counts_the_steps_each_run_trains_not_the_budget_asked(tmp_path):
    """80 steps at 32 a batch train 64 (two updates): the overall line counts 64 per run, and reaches its total."""
    _, lines = tiny_grid(tmp_path / "grid", 80, seeds=(1, 2))
    overall = [line for line in lines if line.startswith("grid: ")]
    assert overall and all("/128 steps" in line for line in overall), overall
    assert "2/2 runs done" in overall[-1] and "| 128/128 steps |" in overall[-1], overall
