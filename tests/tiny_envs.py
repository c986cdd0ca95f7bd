"""Small Gymnasium environments for the PPO tests, registered on import (idempotently).

- ``TinyCounter-v0``: the observation is the number of steps taken in the episode (Box, shape (1,)),
  the reward is 1.0 each step; it never terminates unless ``terminate_at`` is given, so episodes end
  by the time limit (``max_episode_steps``) as truncations.
- ``TinyCounterTerminating-v0``: the counter with ``terminate_at=4``.
- ``TinyNanReward-v0``: like the counter, but the reward is nan from the environment's ``nan_from``-th
  step on (counted over its whole life, not per episode); ``TinyNanObservation-v0`` the same with the
  observation, ``TinyInfFirstObservation-v0`` with an inf observation from reset on, and
  ``TinyHugeReward-v0`` with a finite reward of 3e38, whose discounted returns overflow float32.
- ``TinyTextObservation-v0``: an observation space (``spaces.Text``) the adapters do not support.
"""

from __future__ import annotations

from typing import Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces

COUNTER_ID = "TinyCounter-v0"
TERMINATING_COUNTER_ID = "TinyCounterTerminating-v0"  # the counter with terminate_at=4
TERMINATE_AT = 4
NAN_REWARD_ID = "TinyNanReward-v0"
NAN_OBSERVATION_ID = "TinyNanObservation-v0"  # the observation turns nan at the 40th step
INF_FIRST_OBSERVATION_ID = "TinyInfFirstObservation-v0"  # reset already returns inf
HUGE_REWARD_ID = "TinyHugeReward-v0"  # finite rewards of 3e38 from the 40th step: their returns overflow float32
TEXT_OBS_ID = "TinyTextObservation-v0"


class Counter(gym.Env):
    """Observation = steps taken in this episode; reward 1.0 per step."""

    metadata = {"render_modes": []}

    def __init__(self, terminate_at: Optional[int] = None, render_mode: Optional[str] = None):
        self.terminate_at, self.render_mode = terminate_at, render_mode
        self.observation_space = spaces.Box(0.0, np.inf, (1,), np.float32)
        self.action_space = spaces.Discrete(2)
        self.count = 0

    def _obs(self) -> np.ndarray:
        return np.array([self.count], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.count = 0
        return self._obs(), {}

    def step(self, action):
        self.count += 1
        terminated = self.terminate_at is not None and self.count >= self.terminate_at
        return self._obs(), 1.0, bool(terminated), False, {}


class NanReward(Counter):
    """A counter whose reward (or observation, with ``in_observation``) turns ``bad`` (nan by default) from
    its ``nan_from``-th step on (over all episodes); ``from_reset`` makes even the first observation bad."""

    def __init__(self, nan_from: int = 40, bad: float = float("nan"), in_observation: bool = False,
                 from_reset: bool = False, render_mode: Optional[str] = None):
        super().__init__(render_mode=render_mode)
        self.nan_from, self.bad, self.in_observation, self.from_reset = nan_from, bad, in_observation, from_reset
        self.lifetime_steps = 0

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return (np.full_like(obs, self.bad) if self.from_reset else obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.lifetime_steps += 1
        if self.lifetime_steps >= self.nan_from:
            if self.in_observation:
                obs = np.full_like(obs, self.bad)
            else:
                reward = self.bad
        return obs, reward, terminated, truncated, info


class TextObservation(gym.Env):
    """Observations are strings: no ActorCritic can be built for them."""

    metadata = {"render_modes": []}

    def __init__(self, render_mode: Optional[str] = None):
        self.render_mode = render_mode
        self.observation_space = spaces.Text(max_length=8)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return "hello", {}

    def step(self, action):
        return "hello", 0.0, False, False, {}


def register() -> None:
    for env_id, cls, max_steps, kwargs in ((COUNTER_ID, Counter, None, {}),
                                           (TERMINATING_COUNTER_ID, Counter, None, {"terminate_at": TERMINATE_AT}),
                                           (NAN_REWARD_ID, NanReward, None, {}),
                                           (NAN_OBSERVATION_ID, NanReward, None, {"in_observation": True}),
                                           (INF_FIRST_OBSERVATION_ID, NanReward, None,
                                            {"in_observation": True, "bad": float("inf"), "from_reset": True}),
                                           (HUGE_REWARD_ID, NanReward, None, {"bad": 3e38}),
                                           (TEXT_OBS_ID, TextObservation, 50, {})):
        if env_id not in gym.envs.registry:
            gym.register(env_id, entry_point=cls, max_episode_steps=max_steps, kwargs=kwargs,
                         disable_env_checker=True)


register()
