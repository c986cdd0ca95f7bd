"""``--track``: Weights & Biases as CleanRL's ppo_continuous_action.py has it.

A tracked run's config and TensorBoard scalars reach a W&B run (read back from wandb's offline files with
wandb's own reader, ``wandb leet``), a resume starts a new W&B run that goes on from the checkpoint, and a
request that cannot be met is refused in one line before anything trains. ``--exp-name`` names the default
run folder. The tracking settings say how a run was logged, not what it learned: run folders written
before them still load, and copies of a run that differ only in them count once."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from node_rl.compare.run_records import without_duplicates
from node_rl.compare.run_records import RunRecord
from node_rl.ppo import PPOConfig, resumed_config, train
from node_rl.ppo.run_folder import RunFolder, default_run_dir

from ppo_helpers import TINY, TINY_CONFIG, read_scalars, run_cli, stderr_lines

REPO = Path(__file__).resolve().parent.parent
CARTPOLE = ["--env-id", "CartPole-v1", "--policy", "mlp", *TINY]  # 32-step updates


@pytest.fixture
def offline_wandb(tmp_path, monkeypatch):
    """wandb writing offline runs under tmp_path only: no network, nothing in the user's home."""
    wandb = pytest.importorskip("wandb")
    home = tmp_path / "wandb-home"
    for name in ("WANDB_DIR", "WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(name, str(home))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_CONSOLE", "off")  # pytest captures the output; wandb need not copy it
    yield home / "wandb"
    wandb.teardown()  # wandb keeps its settings (WANDB_DIR too) for the process: the next test sets its own


def leet(command: str, run_folder: Path, *options) -> dict:
    """What ``wandb leet <command>`` reads from an offline run's transaction log."""
    done = subprocess.run([sys.executable, "-m", "wandb", "leet", command, str(run_folder), *options],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def offline_runs(wandb_dir: Path) -> list[dict]:
    """``wandb leet summary`` of each offline run, oldest first (the folders' names give the start to the
    second only); ``"file"`` is the run's transaction log."""
    return sorted((leet("summary", run) for run in wandb_dir.glob("offline-run-*")), key=lambda s: s["start_time"])


def updates_at(summary: dict) -> list[int]:
    """The steps at which the run logged an update's losses."""
    rows = leet("history", Path(summary["file"]), "--keys", "global_step,losses/value_loss")["rows"]
    return [row["global_step"] for row in rows if "losses/value_loss" in row]


def test_a_tracked_run_sends_its_config_and_its_tensorboard_scalars(offline_wandb, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default run folder, runs/<env>__<exp_name>__<seed>__<time>
    assert run_cli([*CARTPOLE, "--total-timesteps", 64, "--track", "--exp-name", "lr-sweep", "--seed", 3]) == 0
    [folder] = (tmp_path / "runs").iterdir()
    assert folder.name.startswith("CartPole-v1__lr-sweep__3__"), folder.name

    [summary] = offline_runs(offline_wandb)
    assert (summary["name"], summary["project"], summary["state"], summary["exit_code"]) == (
        folder.name, "node-rl", "finished", 0)
    saved = json.loads((folder / "config.json").read_text())
    assert summary["config"] == json.loads(json.dumps(saved))  # the whole config, as config.json has it
    assert summary["config"]["track"] is True and summary["config"]["exp_name"] == "lr-sweep"

    # Every TensorBoard scalar of the run, with the same count and last value, at the same steps.
    scalars = read_scalars(folder)
    assert {"charts/episodic_return", "losses/value_loss", "charts/SPS"} <= set(scalars)
    for tag, events in scalars.items():
        mirrored = summary["history_keys"][tag]
        assert mirrored["count"] == len(events), tag
        assert mirrored["last"] == pytest.approx(events[-1].value, rel=1e-6), tag
    assert updates_at(summary) == [32, 64]


def test_a_stopped_run_resumes_into_a_new_wandb_run_that_goes_on_from_the_checkpoint(offline_wandb, tmp_path):
    run_dir = tmp_path / "run"
    config = PPOConfig(env_id="CartPole-v1", policy="mlp", total_timesteps=96, run_dir=str(run_dir), track=True,
                       **TINY_CONFIG)
    assert train(config, stop_after_iterations=1)["status"] == "interrupted"  # as a Ctrl-C in update 1 leaves it
    assert run_cli(["--resume", run_dir, "--no-progress"]) == 0  # tracked as it was

    first, second = offline_runs(offline_wandb)
    assert (first["name"], second["name"]) == ("run", "run")
    assert (first["exit_code"], second["exit_code"], second["state"]) == (130, 0, "finished")
    assert (updates_at(first), updates_at(second)) == ([32], [64, 96])
    assert (first["config"]["resume"], second["config"]["resume"]) == (None, str(run_dir))

    assert run_cli(["--resume", run_dir, "--total-timesteps", 128, "--no-progress", "--no-track"]) == 0
    assert len(list(offline_wandb.glob("offline-run-*"))) == 2  # a resume may stop tracking


def test_track_without_wandb_is_one_line_naming_the_extra_before_anything_trains(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError, as where it is missing
    run_dir = tmp_path / "run"
    assert run_cli([*CARTPOLE, "--total-timesteps", 64, "--track", "--run-dir", run_dir]) == 2
    [line] = stderr_lines(capsys.readouterr().err)
    assert "--track" in line and "pip install 'node-rl[wandb]'" in line, line
    assert not run_dir.exists()


@pytest.mark.parametrize("flags, expected", [
    (["--wandb-project", "mine"], "--wandb-project only applies with --track"),
    (["--wandb-entity", "team", "--wandb-project", "mine"], "--wandb-project, --wandb-entity only apply with"),
    (["--exp-name", "sweep", "--run-dir", "{tmp}/run"], "--exp-name only applies with --track"),
    (["--exp-name", "a/b"], "--exp-name names the run folder, so it cannot hold a path"),
    (["--exp-name", ""], "--exp-name must be a non-empty name"),
])
def test_tracking_settings_that_would_be_ignored_or_cannot_name_a_folder_are_refused(tmp_path, capsys, flags,
                                                                                    expected):
    flags = [flag.replace("{tmp}", str(tmp_path)) for flag in flags]
    assert run_cli([*CARTPOLE, "--total-timesteps", 64, *flags]) == 2
    [line] = stderr_lines(capsys.readouterr().err)
    assert expected in line, line
    assert not (tmp_path / "run").exists()


def test_exp_name_replaces_the_model_in_the_default_run_folder():
    assert default_run_dir(PPOConfig(env_id="CartPole-v1", seed=2)).name.startswith("CartPole-v1__node-rk4__2__")
    assert default_run_dir(PPOConfig(env_id="CartPole-v1", seed=2, exp_name="wide")).name.startswith(
        "CartPole-v1__wide__2__")


def test_a_run_folder_written_before_the_tracking_settings_still_loads_and_resumes():
    folder = REPO / "results" / "paper-budget" / "Humanoid-v5" / "ppo" / "seed-1"
    raw = json.loads((folder / "config.json").read_text())
    assert not {"track", "wandb_project", "wandb_entity", "exp_name"} & set(raw)  # committed before them
    config = RunFolder(folder).saved_run_config()
    assert (config.track, config.wandb_project, config.wandb_entity, config.exp_name) == (False, "node-rl", None, None)
    assert config.env_id == raw["env_id"] and config.total_timesteps == raw["total_timesteps"]
    assert resumed_config(str(folder), {"track": True}).track  # a resume may start tracking it

    del raw["env_id"]  # any other missing field is still refused
    with pytest.raises(ValueError, match="lacks env_id"):
        PPOConfig.from_saved(raw)


def test_copies_of_a_run_that_differ_only_in_tracking_count_once():
    settings = {"env_id": "Acrobot-v1", "policy": "mlp", "learning_rate": 3e-4}

    def record(path, **extra):
        return RunRecord(path=Path(path), env_id="Acrobot-v1", model="ppo", seed=1, steps=64, final_return=1.0,
                         final_ep_len=1.0, elapsed_s=1.0, eval_return=float("nan"), settings={**settings, **extra})

    warnings = []
    kept = without_duplicates([record("old"), record("tracked", track=True, wandb_project="p", wandb_entity="me",
                                                     exp_name="sweep")], warnings.append)
    assert [r.path for r in kept] == [Path("old")] and len(warnings) == 1, warnings
    with pytest.raises(ValueError, match="learning_rate"):  # what it learned still tells runs apart
        without_duplicates([record("old"), record("other", learning_rate=1e-3)], warnings.append)
