"""A run folder's ``module:EnvId`` imports its module only with the user's say-so (issue 25).

Training with ``--env-id module:EnvId`` imports the module: the user named it. A run folder read later
(resume, evaluate, load_policy, compare --runs) may come from anyone, so its config.json alone never
imports code: the user allows it with ``--allow-import MODULE``, ``NODE_RL_ALLOW_IMPORT=MODULE``, by giving
the same ``--env-id`` again when resuming, or by having imported the module already.

Each test writes its own environment module, which leaves a mark file each time it is imported, and
forgets it (sys.modules) after training, as a new process would not have it.
"""

import sys
import uuid

import gymnasium as gym
import pytest

import node_rl
from node_rl.compare.__main__ import main as compare_main
from node_rl.evaluate import main as evaluate_main
from node_rl.ppo import envs

from ppo_helpers import TINY, run_cli, stderr_lines

MODULE_SOURCE = '''
import pathlib
import gymnasium as gym
pathlib.Path(__file__).with_suffix(".imported").write_text("ran")
gym.register("{env_name}", entry_point="gymnasium.envs.classic_control:CartPoleEnv", max_episode_steps=50)
'''


@pytest.fixture
def custom_run(tmp_path, monkeypatch):
    """``(run folder, module name, mark file)``: a finished run of the module's environment, the module
    forgotten afterwards, and nothing allowed yet."""
    module = f"consent_envs_{uuid.uuid4().hex[:8]}"
    env_name = f"Consent{uuid.uuid4().hex[:6]}-v0"
    (tmp_path / f"{module}.py").write_text(MODULE_SOURCE.format(env_name=env_name))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(envs, "_allowed_by_caller", set())
    monkeypatch.delenv(envs.ALLOW_IMPORT_VARIABLE, raising=False)
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", f"{module}:{env_name}", "--policy", "mlp", *TINY, "--total-timesteps", 64,
                    "--run-dir", run_dir]) == 0
    mark = tmp_path / f"{module}.imported"
    assert mark.exists()  # the user's --env-id imported it
    mark.unlink()
    del sys.modules[module]  # as in a new process: neither imported nor registered
    del gym.envs.registry[env_name]
    return run_dir, module, mark


def _one_refusal(err: str, module: str) -> None:
    lines = stderr_lines(err)
    assert len(lines) == 1, lines
    assert f"imports the module {module!r}" in lines[0] and f"--allow-import {module}" in lines[0], lines
    assert envs.ALLOW_IMPORT_VARIABLE in lines[0], lines


def test_evaluate_and_load_policy_refuse_without_a_say_so(custom_run, capsys):
    run_dir, module, mark = custom_run
    capsys.readouterr()
    assert evaluate_main([str(run_dir), "--episodes", "1"]) == 2
    _one_refusal(capsys.readouterr().err, module)
    with pytest.raises(ValueError, match="a run folder alone never imports code"):
        node_rl.load_policy(run_dir)
    assert not mark.exists() and module not in sys.modules


def test_resume_refuses_without_a_say_so(custom_run, capsys):
    run_dir, module, mark = custom_run
    capsys.readouterr()
    assert run_cli(["--resume", run_dir, "--total-timesteps", 96]) == 2
    _one_refusal(capsys.readouterr().err, module)
    assert not mark.exists() and module not in sys.modules


def test_compare_runs_skips_without_a_say_so(custom_run, tmp_path, capsys):
    run_dir, module, mark = custom_run
    capsys.readouterr()
    assert compare_main(["--runs", str(run_dir), "--out", str(tmp_path / "out"), "--no-eval"]) == 2
    err = capsys.readouterr().err
    assert f"skipped {run_dir}" in err and f"--allow-import {module}" in err
    assert not mark.exists() and module not in sys.modules


def test_the_allow_import_flag_lets_evaluate_import_it(custom_run):
    run_dir, module, mark = custom_run
    assert evaluate_main([str(run_dir), "--episodes", "1", "--allow-import", module]) == 0
    assert mark.exists()


def test_the_environment_variable_lets_compare_import_it(custom_run, tmp_path, monkeypatch):
    run_dir, module, mark = custom_run
    monkeypatch.setenv(envs.ALLOW_IMPORT_VARIABLE, f"some.other, {module}")
    assert compare_main(["--runs", str(run_dir), "--out", str(tmp_path / "out")]) == 0  # evaluates it
    assert mark.exists()


def test_giving_the_same_env_id_again_lets_a_resume_import_it(custom_run):
    run_dir, module, mark = custom_run
    env_id = node_rl.ppo.resumed_config(str(run_dir), {}).env_id
    assert run_cli(["--resume", run_dir, "--env-id", env_id, "--total-timesteps", 96]) == 0
    assert mark.exists()


def test_a_module_imported_already_runs_nothing_again(custom_run):
    run_dir, module, mark = custom_run
    __import__(module)  # the user's own import, as a notebook would do
    mark.unlink()
    assert node_rl.load_policy(run_dir).act([0.0, 0.0, 0.0, 0.0]) in (0, 1)
    assert not mark.exists()
