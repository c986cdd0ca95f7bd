"""Every run folder records what produced it, and says so where bits cannot match (issue 25).

"This machine" is patched where a test needs another one: ``provenance.this_machine`` reads
the installed versions, so a test fakes a different mujoco or CPU capability by changing what
it returns, or the record a run wrote.
"""

import json
import shutil

import pytest

from node_rl import load_policy
from node_rl.compare.__main__ import main as compare_main
from node_rl.evaluate import main as evaluate_main
from node_rl.ppo import provenance

from ppo_helpers import TINY, read_summary, run_cli, stderr_lines, train_tiny_run

RECORDED_KEYS = ("python", "torch", "torch_build", "cpu_capability", "numpy", "gymnasium", "mujoco", "box2d", "scipy",
                 "torchdiffeq", "torchode", "node_rl", "commit", "cpu", "torch_threads", "os", "device")


def segments(run_dir) -> list[dict]:
    return json.loads((run_dir / provenance.PROVENANCE_FILE).read_text())["segments"]


def fake_machine(monkeypatch, **changes):
    """Makes this process report another machine: ``changes`` replace what ``this_machine`` returns."""
    real = provenance.this_machine
    monkeypatch.setattr(provenance, "this_machine", lambda device=None: {**real(device), **changes})


def fake_record(run_dir, **changes):
    """Rewrites the run's last segment as if another machine had trained it."""
    record = json.loads((run_dir / provenance.PROVENANCE_FILE).read_text())
    record["segments"][-1]["machine"].update(changes)
    (run_dir / provenance.PROVENANCE_FILE).write_text(json.dumps(record))


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("provenance") / "run")


def test_a_new_run_records_its_machine(finished_run):
    [segment] = segments(finished_run)
    machine = segment["machine"]
    assert set(RECORDED_KEYS) <= set(machine), set(RECORDED_KEYS) - set(machine)
    here = provenance.this_machine()
    assert machine == {**here, "torch_threads": 1}  # the run's own thread count (config torch_threads)
    assert segment["from_step"] == 0 and segment["differs"] == []
    import torch
    assert machine["torch"] == torch.__version__
    assert machine["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert machine["device"] == "cpu"
    summary = read_summary(finished_run)
    assert summary["provenance"] == provenance.PROVENANCE_FILE and summary["ran_elsewhere_from"] == []


def test_the_commit_is_the_checkout_s_own():
    import subprocess
    from pathlib import Path
    root = Path(provenance.__file__).resolve().parents[2]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("node-rl does not run from a git checkout here")
    assert provenance.code_commit().split("+")[0] == head.stdout.strip()


def test_the_same_machine_warns_nowhere(finished_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    capsys.readouterr()
    assert evaluate_main([str(run_dir), "--episodes", "1"]) == 0
    load_policy(run_dir)
    assert run_cli(["--resume", run_dir, "--total-timesteps", 96]) == 0
    assert compare_main(["--runs", str(run_dir), "--out", str(tmp_path / "out"), "--no-eval"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert [s["differs"] for s in segments(run_dir)] == [[], []]


def test_another_mujoco_is_named_in_one_line_everywhere(finished_run, tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    recorded = segments(run_dir)[0]["machine"]["mujoco"]
    fake_machine(monkeypatch, mujoco="0.0.1-other")
    expected = f"mujoco {recorded} (here 0.0.1-other)"
    capsys.readouterr()

    assert evaluate_main([str(run_dir), "--episodes", "1"]) == 0
    warnings = [line for line in stderr_lines(capsys.readouterr().err) if "warning" in line]
    assert len(warnings) == 1 and expected in warnings[0] and str(run_dir) in warnings[0], warnings

    load_policy(run_dir)
    warnings = [line for line in stderr_lines(capsys.readouterr().err) if "warning" in line]
    assert len(warnings) == 1 and expected in warnings[0], warnings
    load_policy(run_dir, warn_if_elsewhere=False)
    assert capsys.readouterr().err == ""

    assert compare_main(["--runs", str(run_dir), "--out", str(tmp_path / "out")]) == 0  # evaluates it too
    warnings = [line for line in stderr_lines(capsys.readouterr().err) if "warning" in line]
    assert len(warnings) == 1 and expected in warnings[0] and "1 of 1 runs" in warnings[0], warnings

    assert run_cli(["--resume", run_dir, "--total-timesteps", 96]) == 0
    warnings = [line for line in stderr_lines(capsys.readouterr().err) if "warning" in line]
    assert len(warnings) == 1 and expected in warnings[0] and "resuming" in warnings[0], warnings


def test_a_resume_elsewhere_is_recorded_and_the_table_flags_it(finished_run, tmp_path, monkeypatch, capsys):
    grid = tmp_path / "grid"
    shutil.copytree(finished_run, grid / "seed-1")
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", "--seed", 2, *TINY, "--total-timesteps", 64,
                    "--run-dir", grid / "seed-2"]) == 0
    fake_record(grid / "seed-2", cpu_capability="AVX512-other", mujoco="0.0.1-other")
    capsys.readouterr()

    # seed 2 continues here, on a machine that differs from its first segment's
    assert run_cli(["--resume", grid / "seed-2", "--total-timesteps", 96]) == 0
    first, later = segments(grid / "seed-2")
    assert later["from_step"] == 64 and later["machine"] == {**provenance.this_machine(), "torch_threads": 1}
    assert any(change.startswith("CPU capability AVX512-other -> ") for change in later["differs"]), later
    assert any(change.startswith("mujoco 0.0.1-other -> ") for change in later["differs"]), later
    assert read_summary(grid / "seed-2")["ran_elsewhere_from"] == [64]

    fake_machine(monkeypatch)  # this process as it is (the table does not depend on it)
    assert compare_main(["--runs", str(grid), "--out", str(tmp_path / "out"), "--no-eval"]) == 0
    table = (tmp_path / "out" / "table.md").read_text()
    section = table[table.index("Provenance:"):]
    assert section.count("- Machine ") == 2, section
    assert "AVX512-other" in section and "mujoco 0.0.1-other" in section
    assert "**Mixed:** the runs come from 2 machines" in section
    assert "**Resumed elsewhere:** CartPole-v1 ppo seed 2 ran on another machine or versions from step 64" in section


def test_one_machine_is_one_line_and_no_flag(finished_run, tmp_path):
    assert compare_main(["--runs", str(finished_run), "--out", str(tmp_path / "out"), "--no-eval"]) == 0
    section = (tmp_path / "out" / "table.md").read_text().split("Provenance:")[1]
    assert section.count("- Machine A (1 run;") == 1 and "Mixed" not in section and "elsewhere" not in section
    here = provenance.this_machine()
    for key in ("cpu", "cpu_capability", "mujoco", "torch", "gymnasium"):
        assert str(here[key]) in section, key


def test_a_run_without_a_record_is_said_so(finished_run, tmp_path):
    run_dir = tmp_path / "old-run"
    shutil.copytree(finished_run, run_dir)
    (run_dir / provenance.PROVENANCE_FILE).unlink()  # as runs trained before node-rl recorded provenance
    assert compare_main(["--runs", str(run_dir), "--out", str(tmp_path / "out"), "--no-eval"]) == 0
    section = (tmp_path / "out" / "table.md").read_text().split("Provenance:")[1]
    assert "Not recorded: 1 of 1 runs (CartPole-v1 ppo seed 1)" in section and "- Machine" not in section
    assert run_cli(["--resume", run_dir, "--total-timesteps", 96]) == 0
    [segment] = segments(run_dir)
    assert segment["from_step"] == 64 and segment["differs"] is None  # nothing earlier to compare with


def test_a_segment_that_trained_nothing_is_replaced(tmp_path):
    provenance.record_segment(tmp_path, 0, __import__("torch").device("cpu"))
    provenance.record_segment(tmp_path, 64, __import__("torch").device("cpu"))
    provenance.record_segment(tmp_path, 64, __import__("torch").device("cpu"))  # stopped before a checkpoint
    assert [s["from_step"] for s in segments(tmp_path)] == [0, 64]


def test_a_damaged_record_is_named(finished_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    (run_dir / provenance.PROVENANCE_FILE).write_text('{"segments": "yes"}')
    capsys.readouterr()
    assert evaluate_main([str(run_dir), "--episodes", "1"]) == 0
    err = capsys.readouterr().err
    assert "is not a provenance record" in err and "what trained it is unknown" in err
