"""Custom environments (issue 10, item 10): ``--env-id module:EnvId`` imports the module that registers the
environment, as gym.make does; constructors without render_mode train, and refuse --video in one line."""

import json
import os
import subprocess
import sys
from pathlib import Path

from node_rl.evaluate import main as evaluate_main

from ppo_helpers import TINY, run_cli, stderr_lines

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


def test_module_colon_env_id_trains_a_custom_environment(tmp_path):
    """In a fresh process, so that only the --env-id's import can have registered the environment."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(TESTS), os.environ.get("PYTHONPATH", "")])}
    run_dir = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "node_rl.ppo", "--env-id", "custom_envs:CustomCorridor-v0",
                             "--policy", "mlp", *TINY, "--total-timesteps", "64", "--run-dir", str(run_dir)],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_id"] == "custom_envs:CustomCorridor-v0" and summary["status"] == "finished"
    # the run folder alone does not import the module: the user says so (tests/test_env_import_consent.py)
    evaluated = subprocess.run([sys.executable, "-m", "node_rl.evaluate", str(run_dir), "--episodes", "2",
                                "--allow-import", "custom_envs"],
                               cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert evaluated.returncode == 0, evaluated.stderr
    assert json.loads(evaluated.stdout.splitlines()[-1])["env_id"] == "custom_envs:CustomCorridor-v0"


def test_a_module_that_cannot_be_imported_is_one_line(tmp_path, capsys):
    assert run_cli(["--env-id", "no_such_module_xyz:Thing-v0", *TINY, "--run-dir", tmp_path / "run"]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "cannot import 'no_such_module_xyz' to register 'Thing-v0'" in lines[0], lines
    assert not (tmp_path / "run").exists()


def test_a_module_that_registers_no_such_env_is_one_line(tmp_path, capsys):
    assert run_cli(["--env-id", "custom_envs:CustomCoridor-v0", *TINY, "--run-dir", tmp_path / "run"]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert "unknown environment id 'CustomCoridor-v0' (after importing 'custom_envs'" in lines[0], lines
    assert "did you mean CustomCorridor-v0" in lines[0], lines


def test_an_env_without_render_mode_trains_and_refuses_video_in_one_line(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "custom_envs:CustomCorridor-v0", "--policy", "mlp", *TINY, "--total-timesteps", 64,
                    "--run-dir", run_dir]) == 0
    capsys.readouterr()
    assert evaluate_main([str(run_dir), "--episodes", "1", "--video", str(tmp_path / "episode.mp4")]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert "cannot render: its constructor takes no render_mode argument" in lines[0], lines
