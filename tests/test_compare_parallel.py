"""``python -m node_rl.compare --jobs N``: the same results as a serial grid, a worker killed with
SIGKILL retried from its checkpoint, a killed driver resumed by the same command, and a run that fails
for its own reason reported (not retried) while the rest of the grid goes on."""

from __future__ import annotations

import json
import os
from pathlib import Path

from node_rl.compare.__main__ import main

from grid_helpers import (GRID_ARGS, MODELS, SEEDS, STEPS, final_returns, finish, kill9, run_folder, start_driver,
                          summary, wait_for, worker_after_first_checkpoint)


def table_returns(out) -> list[list[str]]:
    """The environment, model, seeds, steps and final-return cells of the rows of table.md's first table (the
    second holds the rliable statistics of the same rows)."""
    first_table = (Path(out) / "table.md").read_text().split("\n\n")[0]
    rows = [line.split("|")[1:-1] for line in first_table.splitlines()[2:] if line.startswith("| Acrobot")]
    return [[cell.strip() for cell in row[:5]] for row in rows]


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stream:
            return stream.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def test_jobs_2_trains_the_same_runs_as_jobs_1(serial_grid, tmp_path):
    out = tmp_path / "grid"
    assert main([*GRID_ARGS, "--jobs", "2", "--out", str(out)]) == 0
    assert final_returns(out) == final_returns(serial_grid)
    assert table_returns(out) == table_returns(serial_grid) and len(table_returns(out)) == len(MODELS)


def test_a_worker_killed_with_sigkill_is_retried_and_resumes_from_its_checkpoint(serial_grid, tmp_path):
    out, log = tmp_path / "grid", tmp_path / "driver.log"
    driver = start_driver([*GRID_ARGS, "--jobs", "2", "--out", out], log)
    victim = run_folder(out, "ppo", 1)
    kill9(wait_for(lambda: worker_after_first_checkpoint(victim), 120, "the first checkpoint of ppo seed 1"))
    output = finish(driver, log)
    assert driver.returncode == 0, output
    assert "Acrobot-v1 ppo seed 1: its worker process was killed by SIGKILL; retry 1 of 2" in output, output
    resumed = summary(out, "ppo", 1)
    assert len(resumed["resumes"]) == 1 and 0 < resumed["resumes"][0] < STEPS, resumed  # not from step 0
    assert resumed["iterations"] == STEPS // 1024
    assert final_returns(out) == final_returns(serial_grid)


def test_a_killed_driver_is_resumed_by_the_same_command(serial_grid, tmp_path):
    out, log = tmp_path / "grid", tmp_path / "driver.log"
    args = [*GRID_ARGS, "--jobs", "2", "--out", out]
    driver = start_driver(args, log)
    first = run_folder(out, "ppo", 1)
    wait_for(lambda: worker_after_first_checkpoint(first), 120, "the first checkpoint of ppo seed 1")
    workers = [json.loads((run_folder(out, "ppo", seed) / "worker.json").read_text())["pid"] for seed in SEEDS]
    kill9(driver.pid)
    driver.wait()
    # The workers see their driver gone and stop at their next update, each with a checkpoint.
    wait_for(lambda: not any(alive(pid) for pid in workers), 60, "the orphaned workers to stop", poll_s=0.2)
    assert summary(out, "ppo", 1)["status"] == "interrupted"
    rerun_log = tmp_path / "rerun.log"
    rerun = start_driver(args, rerun_log)
    output = finish(rerun, rerun_log)
    assert rerun.returncode == 0, output
    assert "Acrobot-v1 ppo seed 1: resumed from step" in output, output
    assert summary(out, "ppo", 1)["resumes"] and summary(out, "ppo", 1)["resumes"][0] > 0
    assert final_returns(out) == final_returns(serial_grid)


def test_a_run_that_fails_for_its_own_reason_is_reported_not_retried_and_the_rest_go_on(tmp_path, capsys):
    out = tmp_path / "grid"
    args = ["--env-id", "CartPole-v1", "tiny_envs:TinyNanReward-v0", "--models", "ppo", "--seeds", "1",
            "--total-timesteps", "2048", "--jobs", "2", "--no-eval", "--out", str(out)]
    assert main(args) == 1
    err = capsys.readouterr().err
    failed = out / "tiny_envs:TinyNanReward-v0" / "ppo" / "seed-1"
    assert "tiny_envs:TinyNanReward-v0 ppo seed 1: failed: training stopped at update 1" in err, err
    assert "retry" not in err
    assert json.loads((out / "CartPole-v1" / "ppo" / "seed-1" / "summary.json").read_text())["status"] == "finished"
    table = (out / "table.md").read_text()
    assert "| CartPole-v1 | ppo | 1 | 2,048 |" in table
    failed_rows = [line for line in table.splitlines() if line.startswith("| tiny_envs:TinyNanReward-v0 | ppo | 1 |")]
    assert len(failed_rows) == 1 and "returned a non-finite reward (nan)" in failed_rows[0], table
    worker = json.loads((failed / "worker.json").read_text())
    assert worker["attempt"] == 1
    # The same command again reads the failure; it does not train the run again.
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "tiny_envs:TinyNanReward-v0 ppo seed 1: failed earlier: training stopped at update 1" in err, err
    assert json.loads((failed / "worker.json").read_text()) == worker
    assert os.path.exists(out / "table.md")


def test_ray_without_the_extra_is_a_one_line_error_naming_it(tmp_path, capsys, monkeypatch):
    import node_rl.compare.ray_pool as ray_pool
    real_find_spec = ray_pool.importlib.util.find_spec
    monkeypatch.setattr(ray_pool.importlib.util, "find_spec", lambda name, *a: None if name == "ray" else
                        real_find_spec(name, *a))
    args = ["--env-id", "CartPole-v1", "--models", "ppo", "--seeds", "1", "--ray", "local",
            "--out", str(tmp_path / "g")]
    assert main(args) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err == ["python -m node_rl.compare: error: --ray needs Ray, which is not installed: "
                   "pip install 'node-rl[ray]'"], err
    assert not (tmp_path / "g").exists()
