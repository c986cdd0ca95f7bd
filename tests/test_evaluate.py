"""node_rl.evaluate: runs a trained policy with the run's saved (frozen) normalization statistics."""

import json
import sys

import numpy as np
import pytest
import torch

import node_rl.evaluate as evaluation
from node_rl.evaluate import evaluate, load_policy, main
from node_rl.ppo.checkpoint import load_checkpoint

from node_rl.ppo import PPOConfig, train

from ppo_helpers import TINY, TINY_CONFIG, run_cli, stderr_lines

LIMIT = 50


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("evaluate") / "run"
    # CartPole: reward 1 per step, so a return is its episode's length; classic preset normalizes observations.
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "node", *TINY, "--total-timesteps", 64,
                    "--max-episode-steps", LIMIT, "--run-dir", run_dir]) == 0
    return run_dir


def test_evaluate_returns_the_episodes(run_dir):
    result = evaluate(str(run_dir), episodes=3)
    assert result["env_id"] == "CartPole-v1" and result["episodes"] == 3
    assert len(result["returns"]) == len(result["lengths"]) == 3
    assert all(isinstance(n, int) and 1 <= n <= LIMIT for n in result["lengths"])
    assert result["returns"] == [float(n) for n in result["lengths"]]
    assert result["mean_return"] == pytest.approx(np.mean(result["returns"]))
    assert result["std_return"] == pytest.approx(np.std(result["returns"]))
    assert result["mean_length"] == pytest.approx(np.mean(result["lengths"]))


def test_load_policy_uses_the_saved_normalizer_and_weights(run_dir):
    policy = load_policy(str(run_dir))
    config, agent, normalizer = policy.config, policy.agent, policy.normalizer
    checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
    assert config.normalize_observation is True and normalizer.enabled
    saved = checkpoint["obs_normalizer"]
    assert saved["count"] > 1  # real statistics, not the fresh prior
    np.testing.assert_array_equal(normalizer.stats.mean, saved["mean"])
    np.testing.assert_array_equal(normalizer.stats.var, saved["var"])
    assert normalizer.stats.count == saved["count"]
    for name, tensor in agent.state_dict().items():
        assert torch.equal(tensor, checkpoint["model"][name]), name
    assert not agent.training


def test_evaluation_keeps_the_statistics_frozen(run_dir, monkeypatch):
    seen = {}

    def spying_load_policy(*args, **kwargs):
        policy = load_policy(*args, **kwargs)
        normalizer = policy.normalizer
        original = normalizer.__class__.__call__
        updates = seen.setdefault("updates", [])

        class Spy(normalizer.__class__):
            def __call__(self, obs, update=True):
                updates.append(update)
                return original(self, obs, update)
        normalizer.__class__ = Spy
        seen["normalizer"] = normalizer
        seen["mean"], seen["count"] = normalizer.stats.mean.copy(), normalizer.stats.count
        return policy

    monkeypatch.setattr(evaluation, "load_policy", spying_load_policy)
    evaluate(str(run_dir), episodes=2)
    assert seen["updates"] and not any(seen["updates"])
    np.testing.assert_array_equal(seen["normalizer"].stats.mean, seen["mean"])
    assert seen["normalizer"].stats.count == seen["count"]


def test_deterministic_evaluation_repeats_with_the_same_seed(run_dir):
    first = evaluate(str(run_dir), episodes=3, deterministic=True, seed=7)
    second = evaluate(str(run_dir), episodes=3, deterministic=True, seed=7)
    assert first["deterministic"] is True
    assert first["returns"] == second["returns"] and first["lengths"] == second["lengths"]


def test_main_prints_the_result(run_dir, capsys):
    assert main([str(run_dir), "--episodes", "2", "--deterministic", "--seed", "3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("CartPole-v1: mean return")
    result = json.loads(out[-1])
    assert result["returns"] == evaluate(str(run_dir), episodes=2, deterministic=True, seed=3)["returns"]


def test_evaluation_keeps_the_run_time_limit(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "Acrobot-v1", "--policy", "mlp", *TINY, "--total-timesteps", 32,
                    "--max-episode-steps", 10, "--run-dir", run_dir]) == 0
    result = evaluate(str(run_dir), episodes=2)  # an untrained Acrobot policy never swings up in 10 steps
    assert result["lengths"] == [10, 10] and result["returns"] == [-10.0, -10.0]


def test_main_refuses_a_folder_that_is_not_a_run(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert lines[0].startswith("python -m node_rl.evaluate: error:") and "not a run folder" in lines[0]


def test_main_refuses_a_run_without_a_checkpoint(run_dir, tmp_path, capsys):
    folder = tmp_path / "no-checkpoint"
    folder.mkdir()
    (folder / "config.json").write_text((run_dir / "config.json").read_text())
    assert main([str(folder)]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "no checkpoint at" in lines[0], lines


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_main_refuses_cuda_on_a_cpu_only_machine(run_dir, capsys):
    """As training does (--device cuda -> one line, status 2), not a traceback."""
    assert main([str(run_dir), "--episodes", "1", "--device", "cuda"]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "cuda" in lines[0], lines


def test_main_refuses_zero_episodes(run_dir, capsys):
    assert main([str(run_dir), "--episodes", "0"]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "--episodes must be a positive integer" in lines[0], lines


def test_video_writes_the_first_episode(run_dir, tmp_path):
    """moviepy is in the dev extra, so the video path runs in CI (CartPole renders headless via pygame)."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")  # moviepy's ffmpeg
    video = tmp_path / "episode.mp4"
    result = evaluate(str(run_dir), episodes=2, deterministic=True, video=str(video))
    assert result["video"] == str(video) and video.stat().st_size > 0
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(video))
    assert frames == result["lengths"][0]  # one frame per step of the first episode


def test_video_without_moviepy_says_how_to_get_it(run_dir, tmp_path, capsys, monkeypatch):
    for name in ("moviepy", "moviepy.editor"):  # as if it were not installed: importing it fails
        monkeypatch.setitem(sys.modules, name, None)
    video = tmp_path / "episode.mp4"
    assert main([str(run_dir), "--episodes", "1", "--video", str(video)]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert "--video needs moviepy: pip install moviepy" in lines[0]
    assert not video.exists()


def test_sampled_evaluation_repeats_with_its_seed(tmp_path):
    run_dir = tmp_path / "run"
    train(PPOConfig(**TINY_CONFIG, env_id="CartPole-v1", policy="mlp", total_timesteps=64, run_dir=str(run_dir)))
    first = evaluate(str(run_dir), episodes=3, deterministic=False, seed=5)
    second = evaluate(str(run_dir), episodes=3, deterministic=False, seed=5)
    assert first["returns"] == second["returns"] and first["lengths"] == second["lengths"]


class _BrokenGL:
    """What a MuJoCo env does without a usable OpenGL back end: render raises from deep in the GL stack."""

    def reset(self, seed=None):
        return None, {}

    def render(self):
        raise AttributeError("'NoneType' object has no attribute 'glGetError'")


def test_unavailable_rendering_says_which_gl_back_ends_work(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    with pytest.raises(evaluation.RenderingUnavailable, match=r"MUJOCO_GL=osmesa\).*MUJOCO_GL=egl or MUJOCO_GL=osmesa"):
        evaluation._render_check(_BrokenGL())


def test_evaluation_leaves_the_callers_random_state_alone(run_dir):
    """Issue 10, item 7: compare evaluates between training runs; seeding the global RNG there would change
    whatever the caller draws next."""
    torch.manual_seed(123)
    expected = torch.rand(4)
    torch.manual_seed(123)
    first = evaluate(str(run_dir), episodes=2, deterministic=False, seed=7)  # sampled actions draw from the RNG
    assert torch.equal(torch.rand(4), expected)
    assert evaluate(str(run_dir), episodes=2, deterministic=False, seed=7)["returns"] == first["returns"]


def test_evaluation_is_deterministic_by_default(run_dir, monkeypatch):
    """Issue 30, item 2: as load_policy(...).act, compare's evaluation and SB3's evaluate_policy."""
    from node_rl.adapters.actor_critic import ActorCritic
    sampled = []
    original = ActorCritic.act
    monkeypatch.setattr(ActorCritic, "act", lambda self, obs: sampled.append(obs) or original(self, obs))
    result = evaluate(str(run_dir), episodes=2, seed=3)
    assert result["deterministic"] is True and not sampled
    evaluate(str(run_dir), episodes=1, seed=3, deterministic=False)
    assert sampled  # the spy sees sampling when asked for


def test_main_takes_the_most_likely_action_unless_told_stochastic(run_dir, capsys):
    assert main([str(run_dir), "--episodes", "2", "--seed", "3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("; deterministic actions)") and json.loads(out[-1])["deterministic"] is True
    assert main([str(run_dir), "--episodes", "2", "--seed", "3", "--stochastic"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("; sampled actions)") and json.loads(out[-1])["deterministic"] is False


def test_main_refuses_deterministic_with_stochastic(run_dir, capsys):
    with pytest.raises(SystemExit) as stop:
        main([str(run_dir), "--deterministic", "--stochastic"])
    assert stop.value.code == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "--stochastic: not allowed with argument --deterministic" in lines[0], lines
