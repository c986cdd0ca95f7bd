"""Value targets of a rollout: time-limit truncations bootstrap from the true final observation,
terminations do not, and the rollout's end bootstraps from the next observation; GAE against a
slow reference."""

import numpy as np
import pytest
import torch

from node_rl.ppo.envs import make_vector_env
from node_rl.ppo.episodes import EpisodeTracker
from node_rl.ppo.normalization import ObservationNormalizer, RewardScaler
from node_rl.ppo.rollout import RolloutBuffer, RolloutCollector, gae

from tiny_envs import COUNTER_ID, TERMINATE_AT, TERMINATING_COUNTER_ID


def known_value(obs: torch.Tensor) -> torch.Tensor:
    return 10.0 * obs[:, 0] + 1.0


class KnownValueAgent:
    """Acts 0 always; its value is 10 * counter + 1, so V(final obs) differs from V(reset obs)."""

    ode_blocks = []

    def act(self, obs):
        n = obs.shape[0]
        return torch.zeros(n, dtype=torch.long), torch.zeros(n), known_value(obs)

    def rollout_act(self):  # what the collector acts with (ActorCritic's act, prepared for one rollout)
        return self.act

    def get_value(self, obs):
        return known_value(obs)

    def to_env(self, action):
        return action.numpy()


def collect(num_envs, num_steps, time_limit, gamma, env_id=COUNTER_ID):
    envs = make_vector_env(env_id, num_envs, max_episode_steps=time_limit)
    agent = KnownValueAgent()
    episodes = EpisodeTracker(num_envs)
    collector = RolloutCollector(envs, agent, ObservationNormalizer(1, False, 10.0),
                                 RewardScaler(num_envs, gamma, False, 10.0), episodes, gamma, torch.device("cpu"))
    raw_obs, _ = envs.reset(seed=0)
    collector.start(raw_obs)
    buffer = RolloutBuffer(num_steps, num_envs, 1, torch.device("cpu"))
    global_step, nfe = collector.collect(buffer, 0)
    assert global_step == num_envs * num_steps
    assert np.isnan(nfe)  # no ODE blocks
    last_value = agent.get_value(collector.obs)
    envs.close()
    return buffer, last_value, collector, episodes


def monte_carlo_returns(num_steps, time_limit, gamma, terminate_at=None):
    """The value targets of one env by hand: sum of discounted rewards (1 each) to the episode's end, plus
    gamma^k V(T) where a time limit cut it after k steps, or gamma^k V(next obs) where the rollout ends."""
    episode_length = time_limit if terminate_at is None else min(time_limit, terminate_at)
    truncated = terminate_at is None or terminate_at > time_limit
    targets = []
    for t in range(num_steps):
        counter = t % episode_length  # the observation at step t
        to_episode_end = episode_length - counter
        to_rollout_end = num_steps - t
        k = min(to_episode_end, to_rollout_end)
        target = sum(gamma ** i for i in range(k))
        if to_rollout_end < to_episode_end:  # the rollout ends mid-episode
            target += gamma ** k * (10.0 * (counter + k) + 1.0)
        elif truncated:  # the episode was cut: its true final observation is the counter at the limit
            target += gamma ** k * (10.0 * episode_length + 1.0)
        targets.append(target)
    return np.array(targets)


@pytest.mark.parametrize("num_steps", [17, 20])  # ending mid-episode, and right at a truncation
def test_truncation_bootstraps_from_the_final_observation(num_steps):
    gamma, time_limit, num_envs = 0.9, 5, 2
    buffer, last_value, collector, episodes = collect(num_envs, num_steps, time_limit, gamma)
    # The stored observations restart from 0 after each cut: same-step autoreset.
    np.testing.assert_array_equal(buffer.obs[:, 0, 0].numpy(), np.arange(num_steps) % time_limit)
    ends = buffer.episode_ends[:, 0]
    np.testing.assert_array_equal(np.flatnonzero(ends), np.arange(time_limit - 1, num_steps, time_limit))
    # A truncated step's reward holds gamma * V(final obs) = gamma * (10 T + 1), not gamma * V(0).
    cut_rewards = buffer.rewards[ends == 1, 0]
    np.testing.assert_allclose(cut_rewards, 1.0 + gamma * (10.0 * time_limit + 1.0), rtol=1e-6)
    assert episodes.finished == num_envs * (num_steps // time_limit)
    assert list(episodes.recent_returns) == [float(time_limit)] * episodes.finished  # raw, unbootstrapped

    advantages, returns = buffer.advantages(last_value, gamma, gae_lambda=1.0)
    expected = monte_carlo_returns(num_steps, time_limit, gamma)
    for env in range(num_envs):
        np.testing.assert_allclose(returns[:, env].numpy(), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(advantages.numpy(), returns.numpy() - buffer.values.numpy(), atol=1e-5)


def test_termination_does_not_bootstrap():
    gamma, time_limit, terminate_at, num_steps, num_envs = 0.9, 50, TERMINATE_AT, 14, 2
    buffer, last_value, _, episodes = collect(num_envs, num_steps, time_limit, gamma, TERMINATING_COUNTER_ID)
    ends = buffer.episode_ends[:, 0]
    np.testing.assert_array_equal(np.flatnonzero(ends), [3, 7, 11])
    np.testing.assert_array_equal(buffer.rewards, np.ones((num_steps, num_envs)))  # no value added
    _, returns = buffer.advantages(last_value, gamma, gae_lambda=1.0)
    expected = monte_carlo_returns(num_steps, time_limit, gamma, terminate_at=terminate_at)
    for env in range(num_envs):
        np.testing.assert_allclose(returns[:, env].numpy(), expected, rtol=1e-5, atol=1e-5)
    assert episodes.finished == 2 * 3


def test_final_observations_do_not_update_the_normalizer():
    num_envs, num_steps, time_limit = 2, 12, 5
    envs = make_vector_env(COUNTER_ID, num_envs, max_episode_steps=time_limit)
    normalizer = ObservationNormalizer(1, enabled=True, clip=10.0)
    collector = RolloutCollector(envs, KnownValueAgent(), normalizer, RewardScaler(num_envs, 0.9, False, 10.0),
                                 EpisodeTracker(num_envs), 0.9, torch.device("cpu"))
    collector.start(envs.reset(seed=0)[0])
    collector.collect(RolloutBuffer(num_steps, num_envs, 1, torch.device("cpu")), 0)
    envs.close()
    # the first observations and one per step; the true final ones (counter 5) are only looked at
    assert normalizer.stats.count == pytest.approx(1e-4 + num_envs * (1 + num_steps))
    seen = np.concatenate([np.arange(num_steps + 1) % time_limit] * num_envs)
    assert normalizer.stats.mean[0] == pytest.approx(seen.mean(), rel=1e-4)


def slow_gae(rewards, values, ends, last_value, gamma, lam):
    """A_t = sum_k (gamma lambda)^k delta_{t+k}, summed term by term up to the episode's end."""
    num_steps, num_envs = rewards.shape
    out = np.zeros((num_steps, num_envs))
    for e in range(num_envs):
        for t in range(num_steps):
            total = 0.0
            for k in range(num_steps - t):
                s = t + k
                next_value = last_value[e] if s == num_steps - 1 else values[s + 1, e]
                delta = rewards[s, e] + gamma * next_value * (1.0 - ends[s, e]) - values[s, e]
                total += (gamma * lam) ** k * delta
                if ends[s, e]:
                    break
            out[t, e] = total
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_a_slow_reference(seed):
    rng = np.random.default_rng(seed)
    num_steps, num_envs, gamma, lam = 23, 4, 0.99, 0.95
    rewards = rng.normal(size=(num_steps, num_envs)).astype(np.float32)
    values = rng.normal(size=(num_steps, num_envs)).astype(np.float32)
    ends = (rng.random((num_steps, num_envs)) < 0.15).astype(np.float32)
    ends[-1, 0], ends[:, 1] = 1.0, 0.0  # an env whose last row ends an episode, and one with no ending at all
    ends[5, 2] = ends[6, 2] = 1.0  # two ends in a row (one-step episode)
    last_value = rng.normal(size=num_envs).astype(np.float32)
    got = gae(rewards, values, ends, last_value, gamma, lam)
    np.testing.assert_allclose(got, slow_gae(rewards, values, ends, last_value, gamma, lam), rtol=1e-4, atol=1e-5)


def test_the_trainers_sync_vector_env_steps_as_gymnasiums_and_keeps_the_final_observations():
    """FinalObsSyncVectorEnv drops the per-step info batching only: observations, rewards, endings and the
    final observations of ended episodes are gymnasium's own SyncVectorEnv's."""
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    from node_rl.ppo.envs import FinalObsSyncVectorEnv

    makers = [lambda: gym.make("CartPole-v1", max_episode_steps=7) for _ in range(3)]
    ours, theirs = FinalObsSyncVectorEnv(makers), SyncVectorEnv(makers, autoreset_mode=AutoresetMode.SAME_STEP)
    assert np.array_equal(ours.reset(seed=5)[0], theirs.reset(seed=5)[0])
    rng, ended = np.random.default_rng(0), 0
    for _ in range(40):
        actions = rng.integers(0, 2, size=3)
        (obs, reward, terminated, truncated, info), expected = ours.step(actions), theirs.step(actions)
        for got, want in zip((obs, reward, terminated, truncated), expected[:4]):
            assert np.array_equal(got, want)
        none_ended = np.zeros(3, bool)
        assert np.array_equal(info.get("_final_obs", none_ended), expected[4].get("_final_obs", none_ended))
        for i in np.flatnonzero(terminated | truncated):
            assert np.array_equal(info["final_obs"][i], expected[4]["final_obs"][i])
            ended += 1
        assert set(info) <= {"final_obs", "_final_obs", "final_info", "_final_info"}
    assert ended > 5  # truncations (7 steps) and terminations both happened
