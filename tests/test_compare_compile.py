"""``python -m node_rl.compare --compile``: the grid's new runs train compiled, a compiled run stopped by
Ctrl-C and resumed by the same command ends bit for bit where a straight compiled run ends (whatever its
process compiled before it), and a resume keeps the setting the run started with."""

from __future__ import annotations

import json
import os
import signal

import torch

from node_rl.compare.__main__ import main
from node_rl.compare.worker import RunTask
from node_rl.ppo import PPOConfig
from node_rl.ppo.checkpoint import load_checkpoint

from grid_helpers import finish, run_folder, start_driver, wait_for, worker_after_first_checkpoint

MODELS = ("ppo", "node-rk4")
STEPS = 8192  # 8 updates of the classic preset's 1024 steps
ARGS = ["--env-id", "Acrobot-v1", "--models", *MODELS, "--seeds", "1", "--total-timesteps", str(STEPS),
        "--checkpoint-every", "2", "--no-eval", "--no-progress", "--compile"]


def saved(out, model: str, name: str) -> dict:
    return json.loads((run_folder(out, model, 1) / name).read_text())


def weights(out, model: str) -> dict:
    return load_checkpoint(run_folder(out, model, 1) / "checkpoint.pt")["model"]


def test_a_compiled_grid_stopped_and_resumed_ends_where_a_straight_one_ends(tmp_path):
    # Straight, in this process, after whatever the tests before it compiled. In both grids node-rk4's run
    # compiles in a process that has just compiled ppo's; in the split one, ppo's resumes in a new process.
    straight = tmp_path / "straight"
    assert main([*ARGS, "--out", str(straight)]) == 0

    split, log = tmp_path / "split", tmp_path / "driver.log"
    driver = start_driver([*ARGS, "--out", split], log)
    first = run_folder(split, "ppo", 1)
    wait_for(lambda: worker_after_first_checkpoint(first), 240, "the first checkpoint of ppo seed 1")
    os.killpg(driver.pid, signal.SIGINT)
    output = finish(driver, log)
    assert driver.returncode == 130, output
    stopped = saved(split, "ppo", "summary.json")
    assert stopped["status"] == "interrupted" and 0 < stopped["total_timesteps"] < STEPS, stopped

    rerun_log = tmp_path / "rerun.log"
    rerun = start_driver([*ARGS, "--out", split], rerun_log)
    output = finish(rerun, rerun_log)
    assert rerun.returncode == 0, output
    assert "Acrobot-v1 ppo seed 1: resumed from step" in output, output

    for model in MODELS:
        assert saved(split, model, "config.json")["compile"] is True
        assert saved(split, model, "summary.json")["final_return"] == saved(straight, model, "summary.json")[
            "final_return"], model
        a, b = weights(straight, model), weights(split, model)
        assert list(a) == list(b)
        for name in a:
            assert torch.equal(a[name], b[name]), (model, name)
    assert saved(split, "ppo", "summary.json")["resumes"] == [stopped["total_timesteps"]]


def test_a_resume_keeps_the_compile_setting_the_run_started_with():
    for started_compiled in (False, True):
        task = RunTask(PPOConfig(env_id="Acrobot-v1", run_dir="unused", compile=started_compiled),
                       overrides={"torch_threads": 1, "compile": True})
        overrides = task.resume_overrides()
        assert "compile" not in overrides and overrides["torch_threads"] == 1


def test_the_grids_new_runs_get_compile_only_from_the_flag(tmp_path):
    from node_rl.compare.__main__ import grid_settings, parser, run_overrides
    for flags, expected in (([], {}), (["--compile"], {"compile": True})):
        args = parser().parse_args(["--out", str(tmp_path), *flags])
        grid_settings(args)
        assert {k: v for k, v in run_overrides(args).items() if k == "compile"} == expected


def test_compare_runs_refuses_compile_as_a_grid_flag(tmp_path, capsys):
    assert main(["--runs", str(tmp_path), "--compile", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "--compile sets up a grid to train, but --runs only tabulates finished runs" in err, err
