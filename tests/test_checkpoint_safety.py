"""A checkpoint is data, never code: crafted, foreign and damaged files are one-line refusals (exit 2)
from every command that reads one (issue 10, item 1)."""

import pickle

import numpy as np
import pytest
import torch

from node_rl.compare.__main__ import main as compare_main
from node_rl.evaluate import main as evaluate_main
from node_rl.ppo import checkpoint
from node_rl.ppo.checkpoint import load_checkpoint

from ppo_helpers import run_cli, stderr_lines, train_tiny_run


class RunsCode:
    """Unpickling this calls ``open(marker, 'w')``: what a malicious checkpoint would do, harmlessly."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("safety") / "run", steps=32)


def crafted_copy(finished_run, tmp_path):
    """A copy of the finished run whose checkpoint.pt runs code when unpickled without restrictions."""
    run_dir = tmp_path / "crafted"
    run_dir.mkdir()
    for name in ("config.json", "summary.json"):
        (run_dir / name).write_text((finished_run / name).read_text())
    marker = tmp_path / "code-ran"
    state = torch.load(finished_run / "checkpoint.pt", weights_only=False)  # our own file, just written
    state["payload"] = RunsCode(marker)
    torch.save(state, run_dir / "checkpoint.pt")
    return run_dir, marker


def test_the_crafted_file_would_run_code_if_unpickled_unsafely(finished_run, tmp_path):
    """The fixture is a real attack: a plain unpickler runs it."""
    run_dir, marker = crafted_copy(finished_run, tmp_path)
    torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert marker.exists()


def test_checkpoints_we_write_load_with_weights_only(finished_run):
    state = torch.load(finished_run / "checkpoint.pt", weights_only=True)
    assert set(checkpoint.REQUIRED_KEYS) <= set(state)
    assert isinstance(state["raw_obs"], torch.Tensor) and state["raw_obs"].dtype == torch.float32
    assert isinstance(state["obs_normalizer"]["mean"], torch.Tensor)


def test_resume_refuses_a_crafted_checkpoint_without_running_it(finished_run, tmp_path, capsys):
    run_dir, marker = crafted_copy(finished_run, tmp_path)
    assert run_cli(["--resume", run_dir, "--total-timesteps", 64]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "refused because loading them could run code" in lines[0], lines
    assert not marker.exists()


def test_evaluate_refuses_a_crafted_checkpoint_without_running_it(finished_run, tmp_path, capsys):
    run_dir, marker = crafted_copy(finished_run, tmp_path)
    assert evaluate_main([str(run_dir), "--episodes", "1"]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "cannot read the checkpoint" in lines[0], lines
    assert not marker.exists()


def test_compare_runs_does_not_run_a_crafted_checkpoint(finished_run, tmp_path, capsys):
    run_dir, marker = crafted_copy(finished_run, tmp_path)
    status = compare_main(["--runs", str(tmp_path), "--out", str(tmp_path / "out")])
    assert not marker.exists()
    assert status in (0, 2)  # skipped with a warning, or refused: never a traceback
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("content, phrase", [
    (b"not a checkpoint", "cannot read the checkpoint"),
    (b"", "cannot read the checkpoint"),
    (pickle.dumps([1, 2]), "cannot read the checkpoint"),  # a bare pickle, not torch's zip format
    (pickle.dumps(RunsCode("/nonexistent/marker")), "it is not a node-rl checkpoint"),  # refused at its first opcode
], ids=["text", "empty", "bare-pickle", "bare-pickle-with-code"])
def test_files_that_are_not_checkpoints_are_bad_requests(tmp_path, content, phrase):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=phrase):
        load_checkpoint(path)


def test_a_truncated_checkpoint_is_a_bad_request(finished_run, tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes((finished_run / "checkpoint.pt").read_bytes()[:1000])
    with pytest.raises(ValueError, match="cannot read the checkpoint"):
        load_checkpoint(path)


def test_a_torch_file_that_is_not_a_dict_or_lacks_keys_is_a_bad_request(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save([torch.zeros(2)], path)
    with pytest.raises(ValueError, match="holds a list, not a dict"):
        load_checkpoint(path)
    torch.save({"format": 2, "model": {}}, path)
    with pytest.raises(ValueError, match="lacks config, iteration, global_step"):
        load_checkpoint(path)


def test_a_format_1_checkpoint_with_numpy_arrays_is_refused_safely(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"format": 1, "raw_obs": np.zeros(3)}, path)
    with pytest.raises(ValueError, match="cannot read the checkpoint"):
        load_checkpoint(path)
