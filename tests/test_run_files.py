"""Readable but wrong run files (issue 10, item 10): every one is a one-line refusal naming the file,
exit 2, from --resume and from evaluate; a resume never cuts the budget."""

import json
import shutil

import pytest

from node_rl.evaluate import main as evaluate_main
from node_rl.ppo.checkpoint import load_checkpoint

from ppo_helpers import read_summary, run_cli, stderr_lines, train_tiny_run


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("files") / "run", steps=64)


def _edited(config: dict, **changes) -> dict:
    config = dict(config)
    for key, value in changes.items():
        if value is _DROP:
            config.pop(key)
        else:
            config[key] = value
    return config


_DROP = object()

# (what config.json holds, given the real one) -> a phrase of the one-line message
BAD_CONFIGS = {
    "a-list": (lambda c: [1, 2], "holds a JSON array, not an object"),
    "binary": (lambda c: b"\x80\x81\xfe\xff\x00", "is not JSON text (an undecodable byte at offset 0)"),
    "not-json": (lambda c: "{'env_id': ", "is not valid JSON (Expecting property name"),
    "learning-rate-a-string": (lambda c: _edited(c, learning_rate="abc"),
                               'learning_rate must be a float or null, got "abc"'),
    "seed-a-float": (lambda c: _edited(c, seed=1.5), "seed must be an int, got 1.5"),
    "missing-env-id": (lambda c: _edited(c, env_id=_DROP), "lacks env_id"),
    "edited-env-id": (lambda c: _edited(c, env_id="Acrobot-v1"), "was trained with env_id='CartPole-v1'"),
    "edited-hidden": (lambda c: _edited(c, hidden=128), "was trained with hidden=64"),
    "unknown-env-id": (lambda c: _edited(c, env_id="NoSuchEnv-v0"), "was trained with env_id='CartPole-v1'"),
}


def _broken_copy(finished_run, tmp_path, case):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    make, phrase = BAD_CONFIGS[case]
    content = make(json.loads((finished_run / "config.json").read_text()))
    config_file = run_dir / "config.json"
    if isinstance(content, bytes):
        config_file.write_bytes(content)
    elif isinstance(content, str):
        config_file.write_text(content)
    else:
        config_file.write_text(json.dumps(content))
    return run_dir, phrase


def _one_line(capsys, prog):
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"python -m {prog}: error: "), lines[0]
    return lines[0]


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_resume_refuses_a_wrong_config_json_in_one_line(finished_run, tmp_path, capsys, case):
    run_dir, phrase = _broken_copy(finished_run, tmp_path, case)
    before = (run_dir / "config.json").read_bytes()
    assert run_cli(["--resume", run_dir, "--total-timesteps", 96]) == 2
    line = _one_line(capsys, "node_rl.ppo")
    assert phrase in line and "config.json" in line, line
    assert (run_dir / "config.json").read_bytes() == before  # left as it was, for the user to see


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_evaluate_refuses_a_wrong_config_json_in_one_line(finished_run, tmp_path, capsys, case):
    run_dir, phrase = _broken_copy(finished_run, tmp_path, case)
    assert evaluate_main([str(run_dir), "--episodes", "1"]) == 2
    line = _one_line(capsys, "node_rl.evaluate")
    assert phrase in line and "config.json" in line, line


def test_resume_refuses_a_budget_below_what_was_trained(finished_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    config_before = (run_dir / "config.json").read_text()
    assert run_cli(["--resume", run_dir, "--total-timesteps", 32]) == 2
    line = _one_line(capsys, "node_rl.ppo")
    assert "--total-timesteps 32 is less than the 64 steps this run has already trained" in line
    assert (run_dir / "config.json").read_text() == config_before  # the budget is not lost
    assert json.loads(config_before)["total_timesteps"] == 64


def test_resume_to_the_same_budget_keeps_the_run_finished(finished_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    assert run_cli(["--resume", run_dir, "--total-timesteps", 64]) == 0
    assert read_summary(run_dir)["status"] == "finished"
    assert load_checkpoint(run_dir / "checkpoint.pt")["global_step"] == 64
