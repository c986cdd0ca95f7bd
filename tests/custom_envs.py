"""A user's own environment module, as ``--env-id custom_envs:CustomCorridor-v0`` names it: importing it
registers the environment (nothing else in the tests imports it). Its constructor takes no render_mode,
as many hand-written environments do not."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

ENV_ID = "CustomCorridor-v0"


class Corridor(gym.Env):
    """Walk left or right along a corridor of 5 cells; reaching the right end pays 1 and ends the episode."""

    def __init__(self, length: int = 5):
        self.length = length
        self.observation_space = spaces.Box(0.0, float(length), (1,), np.float32)
        self.action_space = spaces.Discrete(2)
        self.position = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = 0
        return np.array([self.position], np.float32), {}

    def step(self, action):
        self.position = max(0, self.position + (1 if int(action) == 1 else -1))
        done = self.position >= self.length
        return np.array([self.position], np.float32), float(done), done, False, {}


if ENV_ID not in gym.envs.registry:
    gym.register(ENV_ID, entry_point=Corridor, max_episode_steps=20)
