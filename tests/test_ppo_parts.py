"""The PPO pipeline's parts on their own: running statistics, normalization, reward scaling, the
episode window, atomic checkpoints, episode replay, and the PPO update's clipping and early stop."""

import os
import stat
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from gymnasium import spaces

from node_rl.adapters import ActorCritic
from node_rl.ppo.checkpoint import load_checkpoint, save_checkpoint, write_json
from node_rl.ppo.envs import make_vector_env
from node_rl.ppo.episodes import EpisodeTracker
from node_rl.ppo.normalization import ObservationNormalizer, RewardScaler, RunningMeanStd
from node_rl.ppo.update import ppo_update


# -- running statistics and normalization -------------------------------------------------------

def test_running_mean_std_matches_numpy_over_all_batches():
    rng = np.random.default_rng(0)
    batches = [rng.normal(loc=3.0, scale=2.0, size=(n, 3)) * [1.0, 10.0, 0.1] for n in (1, 7, 50, 300, 2)]
    stats = RunningMeanStd((3,))
    for batch in batches:
        stats.update(batch)
    data = np.concatenate(batches)
    n, prior = len(data), 1e-4  # the prior: weight 1e-4 at mean 0, variance 1
    assert stats.count == pytest.approx(n + prior, abs=1e-12)
    exact_mean = data.sum(axis=0) / (n + prior)
    exact_var = (((data - exact_mean) ** 2).sum(axis=0) + prior * (1.0 + exact_mean ** 2)) / (n + prior)
    np.testing.assert_allclose(stats.mean, exact_mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(stats.var, exact_var, rtol=1e-10, atol=1e-12)
    # ... which is numpy's mean and variance up to the prior's weight
    np.testing.assert_allclose(stats.mean, data.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(stats.var, data.var(axis=0), rtol=1e-5)

    restored = RunningMeanStd((3,))
    restored.load_state_dict(stats.state_dict())
    np.testing.assert_array_equal(restored.mean, stats.mean)
    np.testing.assert_array_equal(restored.var, stats.var)
    assert restored.count == stats.count


def test_observation_normalizer_clips_and_returns_float32():
    normalizer = ObservationNormalizer(2, enabled=True, clip=2.0)
    rng = np.random.default_rng(1)
    normalizer(rng.normal(size=(500, 2)))
    outliers = np.array([[100.0, -100.0], [0.0, 0.0]])
    mean_before = normalizer.stats.mean.copy()
    out = normalizer(outliers, update=False)
    np.testing.assert_array_equal(normalizer.stats.mean, mean_before)  # update=False leaves the stats alone
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out[0], [2.0, -2.0])
    expected = (outliers[1] - normalizer.stats.mean) / np.sqrt(normalizer.stats.var + 1e-8)
    np.testing.assert_allclose(out[1], expected, rtol=1e-6)
    assert np.abs(normalizer(rng.normal(scale=50, size=(100, 2)))).max() <= 2.0

    identity = ObservationNormalizer(2, enabled=False, clip=2.0)
    out = identity(outliers)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, outliers)
    assert identity.stats.count == pytest.approx(1e-4)  # not updated


def test_reward_scaler_restarts_the_discounted_return_after_an_episode_end():
    gamma = 0.9
    scaler = RewardScaler(2, gamma, enabled=True, clip=100.0)
    reference = RunningMeanStd(())
    scaler(np.array([1.0, 2.0]), np.array([False, True]))
    reference.update(np.array([1.0, 2.0]))  # env 1's return counts before it restarts
    np.testing.assert_allclose(scaler.discounted_return, [1.0, 0.0])
    out = scaler(np.array([1.0, 1.0]), np.array([False, False]))
    np.testing.assert_allclose(scaler.discounted_return, [1.0 * gamma + 1.0, 1.0])  # env 1 starts afresh
    reference.update(np.array([1.9, 1.0]))
    assert scaler.stats.var == pytest.approx(reference.var, rel=1e-12)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, np.array([1.0, 1.0]) / np.sqrt(reference.var + 1e-8), rtol=1e-6)
    clipped = RewardScaler(1, gamma, enabled=True, clip=3.0)  # one return seen: a tiny std, a huge ratio
    assert clipped(np.array([1.0]), np.array([False]))[0] == 3.0
    negative = RewardScaler(1, gamma, enabled=True, clip=3.0)
    assert negative(np.array([-1.0]), np.array([False]))[0] == -3.0

    # state_dict round-trips (and is a copy, not a view of the live state)
    state = scaler.state_dict()
    copy = RewardScaler(2, gamma, enabled=True, clip=100.0)
    copy.load_state_dict(state)
    scaler.discounted_return[0] = 123.0
    scaler.load_state_dict(state)
    for reward, end in [([0.5, -2.0], [True, False]), ([3.0, 1.0], [False, False])]:
        a = scaler(np.array(reward), np.array(end))
        b = copy(np.array(reward), np.array(end))
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(scaler.discounted_return, copy.discounted_return)
    disabled = RewardScaler(2, gamma, enabled=False, clip=1.0)
    np.testing.assert_array_equal(disabled(np.array([5.0, -5.0]), np.array([False, False])), [5.0, -5.0])


def test_episode_tracker_keeps_the_last_100_episodes():
    tracker = EpisodeTracker(2)
    assert np.isnan(tracker.mean_return) and np.isnan(tracker.mean_length)
    expected = []
    for i in range(120):
        # env 0 ends a one-step episode every step, with return i; env 1 a two-step one every second step (2 + 2)
        ended = tracker.step(np.array([float(i), 2.0]), np.array([True, i % 2 == 1]))
        this_step = [(float(i), 1)] + ([(4.0, 2)] if i % 2 == 1 else [])
        assert ended == this_step
        expected += this_step
    assert tracker.finished == 180
    assert list(tracker.recent_returns) == [r for r, _ in expected[-100:]]
    assert list(tracker.recent_lengths) == [n for _, n in expected[-100:]]
    assert tracker.mean_return == pytest.approx(np.mean([r for r, _ in expected[-100:]]))
    assert tracker.mean_length == pytest.approx(np.mean([n for _, n in expected[-100:]]))

    tracker.step(np.array([1.0, 5.0]), np.array([False, False]))  # both mid-episode
    restored = EpisodeTracker(2)
    restored.load_state_dict(tracker.state_dict())
    assert restored.step(np.array([1.0, 1.0]), np.array([True, True])) == [(2.0, 2), (6.0, 2)]
    assert restored.finished == 182 and len(restored.recent_returns) == 100


# -- checkpoints --------------------------------------------------------------------------------

class Unpicklable:
    def __init__(self, error):
        self.error = error

    def __reduce__(self):
        raise self.error("cannot pickle this")


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_save_checkpoint_is_atomic(tmp_path, error):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"iteration": 1, "weights": torch.arange(5.0)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no temporary left
    before = path.read_bytes()
    with pytest.raises(error):
        save_checkpoint(path, {"iteration": 2, "weights": torch.zeros(5), "bad": Unpicklable(error)})
    assert path.read_bytes() == before  # the old checkpoint is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    state = torch.load(path, weights_only=True)
    assert state["iteration"] == 1 and torch.equal(state["weights"], torch.arange(5.0))

    summary = tmp_path / "summary.json"
    write_json(summary, {"a": 1})
    with pytest.raises(TypeError):
        write_json(summary, {"a": object()})
    assert summary.read_text() == '{\n  "a": 1\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "summary.json"]


def test_load_checkpoint_refuses_other_formats(tmp_path):
    with pytest.raises(ValueError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"format": 99}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="checkpoint format 99"):
        load_checkpoint(tmp_path / "old.pt")


# -- episode replay -----------------------------------------------------------------------------

def _random_actions(space, rng, n):
    if isinstance(space, spaces.Discrete):
        return [np.array([rng.integers(space.n)]) for _ in range(n)]
    return [rng.uniform(space.low, space.high, size=(1, *space.shape)).astype(space.dtype) for _ in range(n)]


def _step_all(envs, actions):
    record = []
    for action in actions:
        obs, reward, terminated, truncated, _ = envs.step(action)
        record.append((obs.copy(), reward.copy(), terminated.copy(), truncated.copy()))
    return record


@pytest.mark.parametrize("steps_before", [7, 45])  # inside the seeded first episode, and after an autoreset
@pytest.mark.parametrize("env_id, limit", [("LunarLander-v3", 30), ("HalfCheetah-v5", 20)])
def test_restore_replay_rebuilds_the_environment_state(env_id, limit, steps_before):
    rng = np.random.default_rng(0)
    original = make_vector_env(env_id, 1, max_episode_steps=limit)
    original.reset(seed=5)
    space = original.single_action_space
    record = _step_all(original, _random_actions(space, rng, steps_before))
    if steps_before > limit:
        assert any(r[2][0] or r[3][0] for r in record)  # an episode ended and the env reset itself
    states = list(original.call("replay_state"))
    last_obs = record[-1][0]

    fresh = make_vector_env(env_id, 1, max_episode_steps=limit)
    fresh.reset(seed=123)  # a different start: restoring must not depend on it
    restored = np.stack(fresh.call("restore_replay", states))
    np.testing.assert_array_equal(restored, last_obs)

    further = _random_actions(space, rng, 2 * limit)  # crosses another time limit and reset
    a, b = _step_all(original, further), _step_all(fresh, further)
    assert any(r[3][0] or r[2][0] for r in a)
    for (obs_a, rew_a, term_a, trunc_a), (obs_b, rew_b, term_b, trunc_b) in zip(a, b):
        np.testing.assert_array_equal(obs_a, obs_b)
        np.testing.assert_array_equal(rew_a, rew_b)
        np.testing.assert_array_equal(term_a, term_b)
        np.testing.assert_array_equal(trunc_a, trunc_b)
    original.close()
    fresh.close()


# -- the PPO update -----------------------------------------------------------------------------

def _update(clip_coef, seed=0, target_kl=None, epochs=10, minibatches=4):
    torch.manual_seed(seed)
    agent = ActorCritic.from_spaces(spaces.Box(-1, 1, (4,)), spaces.Discrete(3), torso="mlp")
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5)
    obs = torch.randn(256, 4)
    with torch.no_grad():
        actions, old_log_probs, _, old_values = agent.get_action_and_value(obs)
    advantages, returns = torch.randn(256), torch.randn(256)
    config = SimpleNamespace(minibatch_size=256 // minibatches, update_epochs=epochs, clip_coef=clip_coef,
                             norm_adv=True, clip_vloss=True, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                             target_kl=target_kl, compile=False)
    losses = ppo_update(agent, optimizer, obs, actions, old_log_probs, old_values, advantages, returns, config)
    with torch.no_grad():
        _, log_probs, _, _ = agent.get_action_and_value(obs, actions)
    log_ratio = log_probs - old_log_probs
    kl = float(((log_ratio.exp() - 1) - log_ratio).mean())
    steps = {int(state["step"]) for state in optimizer.state.values()}
    return kl, float((log_ratio.exp() - 1).abs().max()), steps, losses


@pytest.mark.parametrize("seed", [0, 1])
def test_tiny_clip_keeps_the_policy_close(seed):
    kl_tiny, max_change_tiny, steps, losses = _update(1e-4, seed)
    kl_free, max_change_free, _, losses_free = _update(1e6, seed)  # effectively unclipped
    assert steps == {40}  # all 10 epochs x 4 minibatches ran
    assert kl_tiny < 1e-4 and kl_free > 100 * kl_tiny
    assert max_change_tiny < 0.05 < max_change_free
    assert losses["losses/clipfrac"] > 0.5 and losses_free["losses/clipfrac"] == 0.0
    assert set(losses) >= {"losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/approx_kl",
                           "losses/old_approx_kl", "losses/clipfrac", "losses/explained_variance"}


def test_target_kl_stops_after_the_first_epoch():
    assert _update(0.2, target_kl=1e-9)[2] == {4}  # one epoch of 4 minibatches
    assert _update(0.2, target_kl=None)[2] == {40}
    assert _update(0.2, target_kl=1e9)[2] == {40}


# -- the progress line --------------------------------------------------------------------------

def test_progress_line_and_its_rate_in_a_log_file():
    import io
    from node_rl.ppo.progress import Progress

    stream = io.StringIO()  # not a terminal: a line at most every interval_s, and the final one
    progress = Progress(1000, stream=stream, interval_s=3600)
    assert progress.line(250, float("nan"), 50.0) == \
        "[#####...............] 250/1,000 steps | return - | 50 SPS | ETA 0:00:15"
    assert progress.line(1000, -12.34, 0.0).endswith("| return -12.3 | 0 SPS | ETA ?")
    progress.update(100, 1.0, 10.0)
    progress.update(200, 2.0, 10.0)  # within the interval: not written
    progress.update(1000, 3.0, 10.0, final=True)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and "100/1,000" in lines[0] and "1,000/1,000" in lines[1]
    silent = io.StringIO()
    Progress(1000, enabled=False, stream=silent).update(1000, 1.0, 1.0, final=True)
    assert silent.getvalue() == ""


def test_atomic_writes_set_modes_without_the_umask_and_sync_the_folder(tmp_path, monkeypatch):
    """Issue 10, item 6: the rename is made durable by syncing the folder after it, and the file mode is
    set on the file (changing the process umask, even for a moment, races other threads creating files)."""
    def no_umask(mask):
        raise AssertionError("os.umask must not be called: it is process-wide")
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(descriptor):
        events.append(("fsync-folder" if stat.S_ISDIR(os.fstat(descriptor).st_mode) else "fsync-file"))
        real_fsync(descriptor)

    def replace(source, target):
        events.append("replace")
        real_replace(source, target)

    monkeypatch.setattr(os, "umask", no_umask)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    for path, write in ((tmp_path / "checkpoint.pt", lambda p: save_checkpoint(p, {"iteration": 1})),
                        (tmp_path / "summary.json", lambda p: write_json(p, {"a": 1}))):
        events.clear()
        write(path)
        assert events == ["fsync-file", "replace", "fsync-folder"], events
        assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_compiled_or_eager_falls_back_once_when_compiling_fails(capsys):
    from node_rl.ppo.compiled import CompiledOrEager

    def compiling_fails(x):
        raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")

    loss = CompiledOrEager(lambda x: x * 2, "a test function")
    loss.compiled = compiling_fails  # what torch.compile's wrapper raises without a compiler
    assert torch.equal(loss(torch.tensor([1.0, 2.0])), torch.tensor([2.0, 4.0]))
    assert "torch.compile failed for a test function (RuntimeError: InvalidCxxCompiler" in capsys.readouterr().err
    assert loss.compiled is None and torch.equal(loss(torch.tensor([3.0])), torch.tensor([6.0]))
    assert capsys.readouterr().err == ""  # warned once


def test_compiled_or_eager_raises_the_functions_own_error_and_keeps_compiling(capsys):
    from node_rl.ppo.compiled import CompiledOrEager

    def diverges(x):
        raise ValueError("the ODE diverged")

    loss = CompiledOrEager(diverges, "a test function")
    compiled = loss.compiled = lambda x: diverges(x)
    with pytest.raises(ValueError, match="the ODE diverged"):
        loss(torch.tensor([1.0]))
    assert loss.compiled is compiled and capsys.readouterr().err == ""
