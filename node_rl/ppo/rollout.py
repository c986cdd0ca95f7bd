"""One rollout: its storage and advantages (GAE, ``RolloutBuffer``), and its collection (``RolloutCollector``).

Rows are environment steps ``t``, columns environments. ``episode_ends[t]`` is 1
where the transition at ``t`` ended its episode (terminated or truncated): the
environments autoreset in the same step, so the next row starts a new episode.
A truncated step's reward already includes ``gamma * V(final_obs)`` (the trainer
adds it), so cutting the bootstrap there is right for both kinds of ending.

Collecting one rollout: act, step the environments, record, bootstrap truncations.

The collector owns what runs on between rollouts: the current observation (raw,
and normalized as the networks see it) and the normalization and episode statistics.
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np
import torch

from .compiled import CompiledOrEager
from .episodes import EpisodeTracker
from .normalization import ObservationNormalizer, RewardScaler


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


class NonFiniteData(RuntimeError):
    """An environment returned a nan or inf observation or reward. Caught as it arrives: once it reaches
    the running normalization statistics, every later observation is nan too."""


def check_finite(kind: str, values: np.ndarray, env_name: str, global_step: int) -> None:
    if np.isfinite(values).all():  # one vectorized test per batch: the common case costs little
        return
    flat = values.reshape(len(values), -1)
    bad_envs = np.flatnonzero(~np.isfinite(flat).all(axis=1))
    first = flat[bad_envs[0]][~np.isfinite(flat[bad_envs[0]])][0]
    raise NonFiniteData(f"environment {int(bad_envs[0])} of {env_name} returned a non-finite {kind} ({first}) at "
                        f"step {global_step:,} (envs {', '.join(map(str, bad_envs.tolist()))} of this batch); "
                        "observations and rewards must be finite")


class RolloutCollector:
    def __init__(self, envs, agent, normalize_obs: ObservationNormalizer, scale_reward: RewardScaler,
                 episodes: EpisodeTracker, gamma: float, device: torch.device,
                 on_episode: Optional[Callable[[float, int, int], None]] = None, env_name: str = "the vector env",
                 compile: bool = False):
        self.envs, self.agent, self.gamma, self.device = envs, agent, gamma, device
        self.env_name = env_name  # for error messages
        self.normalize_obs, self.scale_reward, self.episodes = normalize_obs, scale_reward, episodes
        self.on_episode = on_episode  # (return, length, global_step) of each finished episode
        self._ode_blocks = agent.ode_blocks  # looked up once: walking the modules every step costs
        self._on_cpu = device.type == "cpu"
        # --compile: the NODE torso's forward compiled where it traces whole (for an MLP, eager is faster: see
        # compiled.py; a solver that splits the graph would pay a compiled call's overhead per piece)
        traceable = bool(self._ode_blocks) and all(block.traceable for block in self._ode_blocks)
        self._compiled_act = CompiledOrEager(agent.act, "the rollout forward") if compile and traceable else None
        self.raw_obs: Optional[np.ndarray] = None
        self.obs: Optional[torch.Tensor] = None

    def observe(self, raw_obs: np.ndarray, update: bool = True) -> torch.Tensor:
        obs = torch.from_numpy(self.normalize_obs(raw_obs, update))
        return obs if self._on_cpu else obs.to(self.device)  # .to costs a microsecond even when it does nothing

    def start(self, raw_obs: np.ndarray, obs: Optional[torch.Tensor] = None, global_step: int = 0) -> None:
        """Begins from these observations (``obs``: their normalized form, when restored from a checkpoint)."""
        check_finite("observation", raw_obs, self.env_name, global_step)
        self.raw_obs = raw_obs
        self.obs = self.observe(raw_obs) if obs is None else obs.to(self.device)

    def rollout_act(self) -> Callable:
        """What acts in the next rollout: ``obs -> (action, log_prob, value)``."""
        if self._compiled_act is not None:
            return self._compiled_act
        return self.agent.rollout_act()

    @torch.inference_mode()  # cheaper per op than no_grad; the buffer copies the values into normal tensors
    def collect(self, buffer: RolloutBuffer, global_step: int) -> tuple[int, float]:
        """Fills ``buffer``; returns the new global step and the mean ODE evaluations per forward pass
        (nan for an MLP torso)."""
        agent, envs, num_envs = self.agent, self.envs, buffer.num_envs
        nfe_total = 0.0
        act = self.rollout_act()  # the parameters stay as they are until the update
        for step in range(buffer.num_steps):
            global_step += num_envs
            action, log_prob, value = act(self.obs)
            if self._ode_blocks:
                nfe_total += sum(block.nfe for block in self._ode_blocks)
            buffer.store(step, self.obs, action, log_prob, value)
            raw_obs, reward, terminated, truncated, info = envs.step(agent.to_env(action))
            check_finite("reward", reward, self.env_name, global_step)
            check_finite("observation", raw_obs, self.env_name, global_step)
            episode_end = terminated | truncated
            for episode_return, length in self.episodes.step(reward, episode_end):
                if self.on_episode is not None:
                    self.on_episode(episode_return, length, global_step)
            reward = self.scale_reward(reward, episode_end)
            # A time limit cut the episode, not the task: bootstrap from the value of the true last observation
            # (with SAME_STEP autoreset, raw_obs already holds the next episode's first one).
            cut = np.flatnonzero(truncated & ~terminated)
            if cut.size:
                final_raw = np.stack(info["final_obs"][cut])
                check_finite("final observation", final_raw, self.env_name, global_step)
                final_obs = self.observe(final_raw, update=False)
                reward[cut] += self.gamma * agent.get_value(final_obs).cpu().numpy()
            buffer.rewards[step] = reward
            buffer.episode_ends[step] = episode_end
            self.raw_obs, self.obs = raw_obs, self.observe(raw_obs)
        return global_step, (nfe_total / buffer.num_steps) if self._ode_blocks else float("nan")
