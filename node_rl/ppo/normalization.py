"""Observation normalization and reward scaling, with state that goes into the checkpoint.

These are the two wrappers CleanRL's MuJoCo PPO takes from gymnasium
(``NormalizeObservation``, ``NormalizeReward``), kept on the trainer's side
instead: the statistics must be saved, restored and reused by evaluation, and the
true final observation of a truncated episode (``info["final_obs"]``, which
wrappers do not touch) must be normalized the same way as every other one.
"""

from __future__ import annotations

import numpy as np

from .checkpoint import array_of


def clip_to_float32(values: np.ndarray, bound: float) -> np.ndarray:
    """``np.clip(values, -bound, bound)`` as float32, clipping in place (``values`` is a fresh array). The two
    ufuncs give np.clip's bits (nan stays nan) without its Python wrapper, which costs more here than the work."""
    np.maximum(values, -bound, out=values)
    np.minimum(values, bound, out=values)
    return values.astype(np.float32)


class RunningMeanStd:
    """Mean and variance of everything seen so far, merged batch by batch (Chan et al.'s parallel update)."""

    def __init__(self, shape=(), epsilon: float = 1e-4):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = epsilon  # a tiny prior count keeps the first update well defined

    def update(self, batch: np.ndarray) -> None:
        batch = np.asarray(batch, np.float64)
        batch_count = batch.shape[0]
        total = self.count + batch_count
        if batch_count == 1:
            # One env, updated every step: the batch's mean is its row and its variance 0, so the general
            # formula below reduces to these few ops (the same bits, at half the cost).
            delta = batch[0] - self.mean
            self.mean = self.mean + delta / total
            self.var = (self.var * self.count + delta ** 2 * self.count / total) / total
            self.count = total
            return
        # What batch.mean(0) and batch.var(0) compute, without their wrappers' overhead (this runs every step).
        batch_mean = batch.sum(axis=0) / batch_count
        deviation = batch - batch_mean
        batch_var = (deviation * deviation).sum(axis=0) / batch_count
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * batch_count / total
        correction = delta ** 2 * self.count * batch_count / total
        self.var = (self.var * self.count + batch_var * batch_count + correction) / total
        self.count = total

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var, self.count = array_of(state["mean"]), array_of(state["var"]), float(state["count"])


class ObservationNormalizer:
    """``clip((obs - mean) / sqrt(var + eps), -c, c)`` as float32; the identity (cast) when disabled."""

    def __init__(self, size: int, enabled: bool, clip: float, epsilon: float = 1e-8):
        self.enabled, self.clip, self.epsilon = enabled, clip, epsilon
        self.stats = RunningMeanStd((size,))

    def __call__(self, obs: np.ndarray, update: bool = True) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        if not self.enabled:
            return obs.astype(np.float32)
        if update:
            self.stats.update(obs)
        normalized = (obs - self.stats.mean) / np.sqrt(self.stats.var + self.epsilon)
        return clip_to_float32(normalized, self.clip)

    def state_dict(self) -> dict:
        return self.stats.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.stats.load_state_dict(state)


class RewardScaler:
    """Divides rewards by the running std of each env's discounted return, then clips.

    The return restarts when an episode ends (terminated or truncated): the next
    reward belongs to a new episode."""

    def __init__(self, num_envs: int, gamma: float, enabled: bool, clip: float, epsilon: float = 1e-8):
        self.enabled, self.gamma, self.clip, self.epsilon = enabled, gamma, clip, epsilon
        self.stats = RunningMeanStd(())
        self.discounted_return = np.zeros(num_envs, np.float64)

    def __call__(self, reward: np.ndarray, episode_end: np.ndarray) -> np.ndarray:
        reward = np.asarray(reward, np.float64)
        if not self.enabled:
            return reward.astype(np.float32)
        self.discounted_return = self.discounted_return * self.gamma + reward
        self.stats.update(self.discounted_return)
        self.discounted_return[episode_end] = 0.0
        scaled = reward / np.sqrt(self.stats.var + self.epsilon)  # the divisor() formula, inline on the hot path
        return clip_to_float32(scaled, self.clip)

    def divisor(self) -> float:
        """What rewards are divided by now: ``sqrt(var + eps)`` of the discounted return (1 when disabled)."""
        return float(np.sqrt(self.stats.var + self.epsilon)) if self.enabled else 1.0

    def state_dict(self) -> dict:
        return {"stats": self.stats.state_dict(), "discounted_return": self.discounted_return.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.stats.load_state_dict(state["stats"])
        self.discounted_return = array_of(state["discounted_return"])
