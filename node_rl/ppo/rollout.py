"""One rollout's storage and its advantages (GAE).

Rows are environment steps ``t``, columns environments. ``episode_ends[t]`` is 1
where the transition at ``t`` ended its episode (terminated or truncated): the
environments autoreset in the same step, so the next row starts a new episode.
A truncated step's reward already includes ``gamma * V(final_obs)`` (the trainer
adds it), so cutting the bootstrap there is right for both kinds of ending.
"""

from __future__ import annotations

import numpy as np
import torch


class RolloutBuffer:
    def __init__(self, num_steps: int, num_envs: int, obs_size: int, device: torch.device):
        self.num_steps, self.num_envs, self.device = num_steps, num_envs, device
        self.obs = torch.zeros(num_steps, num_envs, obs_size, device=device)
        self.actions = None  # allocated on the first step, in the head's dtype and shape
        self.log_probs = torch.zeros(num_steps, num_envs, device=device)
        self.values = torch.zeros(num_steps, num_envs, device=device)
        self.rewards = np.zeros((num_steps, num_envs), np.float32)
        self.episode_ends = np.zeros((num_steps, num_envs), np.float32)

    def store(self, step: int, obs, action, log_prob, value) -> None:
        if self.actions is None:
            self.actions = torch.zeros(self.num_steps, *action.shape, dtype=action.dtype, device=self.device)
        self.obs[step] = obs
        self.actions[step] = action
        self.log_probs[step] = log_prob
        self.values[step] = value

    def advantages(self, last_value: torch.Tensor, gamma: float, gae_lambda: float):
        """``(advantages, returns)`` by generalized advantage estimation, as ``(num_steps, num_envs)`` tensors."""
        values = self.values.cpu().numpy()
        advantages = gae(self.rewards, values, self.episode_ends, last_value.cpu().numpy(), gamma, gae_lambda)
        advantages = torch.from_numpy(advantages).to(self.device)
        return advantages, advantages + self.values

    def flat(self):
        """``obs, actions, log_probs, values`` with the step and env axes merged (for minibatches)."""
        batch = self.num_steps * self.num_envs
        return (self.obs.reshape(batch, -1), self.actions.reshape(batch, *self.actions.shape[2:]),
                self.log_probs.reshape(batch), self.values.reshape(batch))


def gae(rewards: np.ndarray, values: np.ndarray, episode_ends: np.ndarray, last_value: np.ndarray,
        gamma: float, gae_lambda: float) -> np.ndarray:
    """Advantages ``A_t = sum_k (gamma lambda)^k delta_{t+k}`` within each episode, where
    ``delta_t = r_t + gamma V(s_{t+1}) (1 - end_t) - V(s_t)``; ``last_value`` is ``V`` of the
    observation after the last row. NumPy, because the loop is over single time rows."""
    num_steps = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    running = np.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(num_steps)):
        continues = 1.0 - episode_ends[t]
        delta = rewards[t] + gamma * next_value * continues - values[t]
        running = delta + gamma * gae_lambda * continues * running
        advantages[t] = running
        next_value = values[t]
    return advantages
